"""The policy server and its client: a policy on one machine, the robot (or the simulator) on another.

``protocol`` declares the messages (gRPC + protobuf, no code generation), ``codec`` turns observations
into them and checks them, ``server`` serves a checkpoint (``panoptes serve``), ``client`` is the
runner's ``ChunkPolicy`` on the other side (``--policy-server HOST:PORT``). See docs/serve.md.
"""
