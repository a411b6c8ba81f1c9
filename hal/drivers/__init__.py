"""Real device drivers: a codec plus a thin transport adapter on a shared base.

Each driver is registered in the ``prosthesis.devices`` entry-point group and
is built by :func:`hal.build.build_hardware_hal` as ``cls.from_config(name,
params, context)``. No driver knows whether it talks to hardware or an emulator.
"""
