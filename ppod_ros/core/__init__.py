"""The transport-agnostic core: step protocol, wire layouts, episodes, typed config, algorithm registry
and the pure session classes every node delegates to. Nothing here imports rclpy."""
