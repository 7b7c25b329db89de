"""Dynamixel Protocol 2.0 arms through dynamixel-sdk: control tables, bus, arm, calibration."""

from panoptes_hw.dynamixel.arm import ArmConfig, ArmState, DynamixelArm
from panoptes_hw.dynamixel.bus import BusConfig, DynamixelBus
from panoptes_hw.dynamixel.calibration import ArmCalibration, calibrate, identity_calibration
from panoptes_hw.dynamixel.control_table import HardwareError, OperatingMode, Reg, get_control_table
from panoptes_hw.dynamixel.errors import (
    CalibrationError,
    CommunicationError,
    DynamixelError,
    ServoFault,
    ServoFaultError,
    SetupError,
    StatusPacketError,
    TorqueOffError,
)

__all__ = [
    "ArmCalibration",
    "ArmConfig",
    "ArmState",
    "BusConfig",
    "CalibrationError",
    "CommunicationError",
    "DynamixelArm",
    "DynamixelBus",
    "DynamixelError",
    "HardwareError",
    "OperatingMode",
    "Reg",
    "ServoFault",
    "ServoFaultError",
    "SetupError",
    "StatusPacketError",
    "TorqueOffError",
    "calibrate",
    "get_control_table",
    "identity_calibration",
]
