"""The real-time runtime: deadline-paced loop, safety supervisor, topic bus and MCAP recorder."""
