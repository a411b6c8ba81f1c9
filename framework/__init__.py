"""prosthesis-control's core. Importing it pins the numerical libraries' CPU dispatch before
numpy loads, so seeded runs give the same bits on every x86-64-v3 machine (framework/_numerics.py)."""

from framework._numerics import pin_cpu_dispatch

pin_cpu_dispatch()
