"""Test harnesses for vvdyno-rt (not shipped). vcan_guest: real SocketCAN vcan0 natively or in QEMU."""
