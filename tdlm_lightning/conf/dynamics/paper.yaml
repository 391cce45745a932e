# The paper's literal Appendix C update (its kinetic temperature is ~ kT*dt; see docs/integrator.md).
defaults:
  - baoa
  - _self_
scheme: paper
