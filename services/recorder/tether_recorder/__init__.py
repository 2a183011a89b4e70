"""tether_recorder: MCAP recording, episode reading, replay and Rerun viewing."""
