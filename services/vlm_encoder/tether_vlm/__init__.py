"""tether-vlm."""
