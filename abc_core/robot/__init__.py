"""The robot side: the wire format, the openpi-compatible policy server and its client, the safety layer and the
asynchronous 30 Hz deployment loop."""
