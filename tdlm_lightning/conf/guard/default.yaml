enabled: true
kinetic_temperature_max: null   # null: 10 x (2 (E(0) + K(0)) / n_dof + T), unreachable by a correct trajectory
kinetic_temperature_min: 0.0
window: 0.0                     # MD time the kinetic temperature may stay out of band before the run stops
