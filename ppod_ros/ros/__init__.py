"""Everything that talks ROS 2: discovery defaults, typed parameters, the executor, node runtime,
message codecs and the topic table."""
