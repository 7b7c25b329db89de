"""A software Dynamixel Protocol 2.0 servo chain on a pseudo-terminal, for tests and demos."""

from panoptes_hw.emulator.servo_chain import EmulatorConfig, ServoChain

__all__ = ["EmulatorConfig", "ServoChain"]
