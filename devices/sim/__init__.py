"""Simulators of the platform devices: real Modbus RTU peers on pseudo-terminals with physics, and a relay.

For demos and tests only; a production install talks to hardware through the drivers one level up."""
