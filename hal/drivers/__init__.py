"""Real device drivers: a codec plus a thin transport adapter on a shared base.

Each driver is registered in the ``prosthesis.devices`` entry-point group and
is built by :func:`hal.build.open_hardware` (and, with generated specs, :func:`hal.build.open_emulated`) as ``cls.from_config(name,
params, context)``. No driver knows whether it talks to hardware or an emulator.
"""
