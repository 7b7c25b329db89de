"""panoptes-hw: the RoboPanoptes hardware behind panoptes' robot interfaces (panoptes.interfaces).

Dynamixel arms (``panoptes_hw.dynamixel``), UVC cameras in capture processes with shared memory
(``panoptes_hw.cameras``), the real robot as a FrameSource/JointSource/JointSink
(``panoptes_hw.robot``), leader-follower recording (``panoptes_hw.teleop``), hardware rollout
(``panoptes_hw.rollout``) and a software Protocol 2.0 servo chain on a pseudo-terminal for tests
(``panoptes_hw.emulator``). Importing this package touches no serial port, camera or file.
"""

__version__ = "0.1.0"
