# Underdamped Langevin MD with elastic walls at +/-1 (Appendix C; conventions in DESIGN.md).
scheme: baoa         # baoa (samples kT exactly) | paper (literal Appendix C update)
dt: 0.01
temperature: 1.0e-5  # kT of the heat bath (where the schedule ends)
friction: 1.0e-3     # a rate per unit MD time: velocity damping exp(-friction*dt) per step
mass: 1.0
init_velocity: maxwell   # maxwell | zero
schedule:            # the heat bath's kT(t), ending at `temperature` (docs/temperature_protocols.md)
  kind: quench       # quench | linear | exponential | stepped
  T_start: null      # kT up to t_start (null: `temperature`; must be set unless quench)
  t_start: 0.0       # MD time at which kT leaves T_start
  t_end: null        # MD time at which kT reaches `temperature` (null: t_max; not used by quench)
  jumps: 4           # stepped: jumps by equal factors at equal intervals, the last at t_end
