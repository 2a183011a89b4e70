"""tether-expert."""
