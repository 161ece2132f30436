"""Pure, rclpy-free session classes: the logic of each node, testable without DDS.

A node goes callback -> session -> publish: it decodes a message, hands it to its session, and
carries out what the session asks of it through a small output port (publish a step, call the
reset service, log). Time is passed in explicitly (``now``, monotonic seconds), so every state
machine here is unit-tested deterministically.
"""
