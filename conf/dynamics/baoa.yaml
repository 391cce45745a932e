# Underdamped Langevin MD with elastic walls at +/-1 (Appendix C; conventions in DESIGN.md).
scheme: baoa         # baoa (samples kT exactly) | paper (literal Appendix C update)
dt: 0.01
temperature: 1.0e-5  # kT
friction: 1.0e-3     # a rate per unit MD time: velocity damping exp(-friction*dt) per step
mass: 1.0
init_velocity: maxwell   # maxwell | zero
