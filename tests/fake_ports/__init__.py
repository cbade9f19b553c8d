"""pyserial URL handlers for tests (``serial.protocol_handler_packages`` gets ``fake_ports``):
``slowuart://NAME``, a port whose output drains at a set rate on a simulated clock."""
