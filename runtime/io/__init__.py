"""Plant interfaces: the UDP bridge protocol, the host-side bridge and the plant emulator."""
