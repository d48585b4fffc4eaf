"""Simulation: the controlled SDE on many sample paths, and the deterministic reference.

:mod:`.noise` draws the Brownian increments (counter-based: path i's increments depend only on
(seed, i)); :mod:`.scheme` is the Euler–Maruyama / Milstein step, written once; :mod:`.sde` is
the differentiable rollout and :mod:`.sweep` the buffered forward-only one; :mod:`.reference`
solves the noise-free problem that gives v_ref and x_ref. The layer sits on the foundations (the
policy, the systems, :mod:`risk_control.checks`) and may import only them. The public names of
the noise, the scheme and the rollouts are re-exported here.
"""
from .noise import BLOCK, NoiseSource, block_seed, chunk_bounds
from .scheme import SCHEMES, additive_diffusions, check_scheme, diffusion_term, euler_step
from .sde import Rollout, check_inputs, simulate
from .sweep import fast_method, fast_rollout

__all__ = ["BLOCK", "NoiseSource", "block_seed", "chunk_bounds", "SCHEMES", "additive_diffusions", "check_scheme",
           "diffusion_term", "euler_step", "Rollout", "check_inputs", "simulate", "fast_method", "fast_rollout"]
