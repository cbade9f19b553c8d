"""mocapd.drivers: everything that touches a device or a wire (cameras, serial, CAN, OSC, WebSocket)."""
