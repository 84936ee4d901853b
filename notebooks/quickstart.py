# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       format_name: percent
# ---

# %% [markdown]
# # jaxballast quickstart
#
# Fill a box with ballast grains, look at the bed, save it and carry on from the saved file.
# Runs as plain Python (`python notebooks/quickstart.py`) or as a notebook through jupytext.
# Set `JAXBALLAST_SMOKE=1` to run it tiny (the tests do); `JAXBALLAST_OUT` picks the output
# folder (default `runs/quickstart`).

# %%
import os
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # float64, as the CLI's default

import jax.numpy as jnp  # noqa: E402

import jaxballast as jb  # noqa: E402
from jaxballast import _metrics, viz  # noqa: E402
from jaxballast.scenes import FillSpec, fill, fill_scene  # noqa: E402

SMOKE = os.environ.get("JAXBALLAST_SMOKE", "0") == "1"
OUT = Path(os.environ.get("JAXBALLAST_OUT", "runs/quickstart"))
N_GRAINS, T_MAX = (4, 0.05) if SMOKE else (120, 2.0)

# %% [markdown]
# ## Build the scene and drop the grains
# `fill_scene` generates grains from the default 25-60 mm grading, places them above an open
# box and returns the scene, the state at rest and the inner box `(x0, y0, x1, y1)` in metres.
# `fill` integrates under gravity until the grains settle or `T_MAX` seconds of model time.

# %%
scene, state, box = fill_scene(FillSpec(n_grains=N_GRAINS, seed=0))
run = fill(scene, state, t_max=T_MAX)
final = run.final
print(f"t = {float(final.t):.3f} s after {int(run.solution.steps)} steps; "
      f"settled: {bool(run.solution.settled)}")  # fmt: skip

# %% [markdown]
# ## Metrics
# Metric functions take the poses of all bodies: the grains, then the (here fixed) boundaries.

# %%
shapes = run.scene.shapes
q = jnp.concatenate([final.q, run.scene.motion.pose0])
v = jnp.concatenate([final.v, jnp.zeros_like(run.scene.motion.pose0)])
x0, y0, x1, _ = box
height = float(jnp.mean(_metrics.surface_height(shapes, q, jnp.linspace(x0, x1, 9))))
bed = jnp.array([x0, y0, x1, max(height, 1e-3)])
print({k: round(float(val), 5) for k, val in _metrics.summary(shapes, q, v, bed).items()})

# %% [markdown]
# ## Picture: grains coloured by contact force, with force chains

# %%
cf = jb.contacts_of(run.scene, final)
force = _metrics.contact_force_per_grain(shapes.n_bodies, cf.body_a, cf.body_b, cf.force, cf.mask)
ax = viz.plot_grains(shapes, q, force, label="summed contact force (N/m)")
chains = _metrics.force_chain_segments(q, cf.body_a, cf.body_b, cf.force, cf.mask, N_GRAINS)
viz.plot_force_chains(chains, ax=ax)
viz.save(ax, OUT / "grains.png", overwrite=True)

# %% [markdown]
# ## Save, load and continue
# `jb.save` writes the scene and the state to one file; a loaded state continues exactly.

# %%
jb.save(OUT / "state.npz", run.scene, final, overwrite=True)
scene2, state2 = jb.load(OUT / "state.npz")
dt = float(jb.stable_step(scene2.params, scene2.shapes, scene2.n_grains))
a = jb.solve(run.scene, final, 50, dt).final
b = jb.solve(scene2, state2, 50, dt).final
print("continued identically:", bool(jnp.array_equal(a.q, b.q) & jnp.array_equal(a.v, b.v)))
