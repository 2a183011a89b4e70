"""tether training: recorded episodes -> training samples -> a trained tiny policy; scripted
demonstrations and closed-loop evaluation through the real distributed stack."""
