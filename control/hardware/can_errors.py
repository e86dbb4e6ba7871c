"""Which SocketCAN error frames stop the robot (the classes of linux/can/error.h).

python-can's socketcan bus subscribes to every error class. Most report a single event
the protocol recovers from by itself: a lost arbitration, a bit or stuff error, a missing
acknowledgement, the controller's error counters crossing the warning level, the controller
back to error-active or restarted after bus-off. What those cost shows in the replies (late
or missing: the watchdog's business). Bus-off, error-passive and a transmit timeout mean
that frames no longer get through: the robot goes to SAFE.
"""

from __future__ import annotations

import can

CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_CRTL = 0x004  # controller problem, detail in data[1]
CAN_ERR_BUSOFF = 0x040
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20


def stopping_error(msg: can.Message) -> str | None:
    """What an error frame says that must stop the robot, or None for an event the bus
    recovers from."""
    error_class = msg.arbitration_id
    if error_class & CAN_ERR_BUSOFF:
        return "bus-off"
    if error_class & CAN_ERR_TX_TIMEOUT:
        return "transmit timeout"
    if (error_class & CAN_ERR_CRTL and len(msg.data) > 1
            and msg.data[1] & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE)):
        return "controller error-passive"
    return None
