"""User-facing tools: the ``ppod`` command, the launcher, topic tools, tele-op capture and demos."""
