"""Episode files: rosbag2 MCAP bags (:mod:`ppod_ros.io.bags`)."""
