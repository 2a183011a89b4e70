"""tether-gateway."""
