from tether_cli.main import main

raise SystemExit(main())
