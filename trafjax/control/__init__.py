"""Optimal control through the differentiable simulator: ``optimal`` computes the fuel-optimal
AV speed plans behind a replayed I-24 drive (the bound beside Table 6.4)."""
