"""tether-orchestration."""
