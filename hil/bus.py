"""Opening the bus: every setting comes from the caller, none from python-can's configuration
files or environment variables, so that nothing but the command line chooses the bus."""

from __future__ import annotations

import can

INTERFACES = ("socketcan", "virtual", "udp_multicast", "pcan", "kvaser", "vector", "ixxat", "slcan")


def open_bus(interface: str, channel: str, bitrate: int | None = None, fd: bool = False,
             data_bitrate: int | None = None, receive_own_messages: bool = False) -> can.BusABC:
    """A python-can bus from explicit arguments only.

    On SocketCAN the bit rates belong to the network interface (``ip link set can0 type can
    bitrate ...``) and are not passed; on other interfaces they are.
    """
    if not interface:
        raise ValueError("interface must be given, e.g. socketcan")
    if not channel:
        raise ValueError("channel must be given, e.g. can0 or vcan0")
    kwargs: dict = {"interface": interface, "channel": channel, "fd": fd,
                    "receive_own_messages": receive_own_messages}
    if interface not in ("socketcan", "virtual"):
        if bitrate is not None:
            kwargs["bitrate"] = bitrate
        if fd and data_bitrate is not None:
            kwargs["data_bitrate"] = data_bitrate
    # ignore_config: python-can would otherwise merge ~/.canrc, can.ini and CAN_* variables
    return can.Bus(ignore_config=True, **kwargs)
