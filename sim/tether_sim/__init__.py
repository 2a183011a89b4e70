"""tether-sim."""
