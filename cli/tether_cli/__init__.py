"""tether-cli."""
