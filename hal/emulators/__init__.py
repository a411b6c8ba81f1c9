"""Device emulators on the far side of the real transports, driven by the
simulated world through :class:`hal.interfaces.WorldSensors`.

Each emulator speaks the device's wire protocol (CANopen CiA 402, SRI CAN
frames, Yost binary over a pseudo-terminal, INSL over UDP) and takes a
:class:`hal.faults.FaultChannel` from the shared fault plan.
"""
