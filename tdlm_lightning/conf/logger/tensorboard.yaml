tensorboard: true   # event files in <run dir>/tensorboard
