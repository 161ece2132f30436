"""``ppod view``: a browser view of a running stack (see docs/view.md).

``model`` (no rclpy: tiles, badges, schedule, curves, tele-op, capture), ``node`` (the rclpy adapter),
``web`` (aiohttp: the page and its WebSocket), ``foxglove_bridge`` (``--foxglove``), ``app`` (the CLI).
"""
