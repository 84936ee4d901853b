# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       format_name: percent
# ---

# %% [markdown]
# # Ensembles: many beds as one batched program
#
# A ballast bed is one draw of a random process (the grains' shapes, sizes and where they
# fall), so a single run says little about porosity: what a study needs is its spread over
# beds. `jb.ensemble` runs many members (here beds of different seeds, poured into the same
# box) as one `jax.vmap`-ped program, sharded over the devices when there are several. This
# notebook pours an ensemble, shows the spread of porosity over the seeds as the beds
# settle, and measures the throughput against a Python loop of single runs.
# Runs as plain Python (`python notebooks/ensembles.py`) or as a notebook through jupytext.
# `JAXBALLAST_SMOKE=1` runs it tiny (the tests do); `JAXBALLAST_OUT` picks the output folder
# (default `runs/ensembles`).

# %%
import dataclasses
import os
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jaxballast as jb  # noqa: E402
from jaxballast import viz  # noqa: E402
from jaxballast.scenes import FillSpec, fill_scene  # noqa: E402

SMOKE = os.environ.get("JAXBALLAST_SMOKE", "0") == "1"
OUT = Path(os.environ.get("JAXBALLAST_OUT", "runs/ensembles"))
MEMBERS, N_GRAINS, DURATION, N_SAVES = (2, 10, 0.3, 4) if SMOKE else (8, 40, 1.0, 20)

# %% [markdown]
# ## The members: one bed per seed, all in the first seed's box
# Members of one ensemble share their static configuration (number of grains and
# boundaries, physics switches), so every bed is poured into the box of the first
# (`FillSpec.in_box`). Their grains differ; buffers are sized for the largest.

# %%
spec = FillSpec(n_grains=N_GRAINS, seed=0)
scenes, states = [], []
for seed in range(MEMBERS):
    scene, state, box = fill_scene(spec)
    scenes.append(scene)
    states.append(state)
    spec = dataclasses.replace(spec.in_box(scenes[0].container), seed=seed + 1)
print(f"{MEMBERS} beds of {N_GRAINS} grains in the box {np.round(box, 3)} m")

# %% [markdown]
# ## Pour them together
# One call runs every member for `DURATION` s at the smallest stable step of the members,
# saving the metric series; a member whose buffers overflow makes the batch grow them and
# run again (an error names a member that fails).

# %%
dt = float(min(float(jb.stable_step(s)) for s in scenes))
ens = jb.ensemble(scenes, states, DURATION, dt, n_saves=N_SAVES, series=True)
ts = np.asarray(ens.solution.ts)[0]  # (T,): the same save times for every member
porosity = np.asarray(ens.solution.series["porosity"])  # (members, T)
final = porosity[:, -1]
mean, std = float(np.mean(final)), float(np.std(final, ddof=1)) if MEMBERS > 1 else 0.0
print(f"final porosity over {MEMBERS} seeds: mean {mean:.4f}, standard deviation {std:.4f}, "
      f"standard error of the mean {std / np.sqrt(MEMBERS):.4f}")  # fmt: skip

# %% [markdown]
# ## The spread of porosity over the seeds
# Each thin line is one bed; the band is the mean plus or minus one standard deviation over
# the seeds at each save.

# %%
fig, ax = plt.subplots(figsize=(6, 3.5), layout="constrained")
for row in porosity:
    ax.plot(ts, row, color="0.6", lw=0.8)
centre = porosity.mean(axis=0)
spread = porosity.std(axis=0, ddof=1) if MEMBERS > 1 else np.zeros_like(centre)
ax.fill_between(ts, centre - spread, centre + spread, alpha=0.3, label="mean +- 1 sd")
ax.plot(ts, centre, color="C0", label="mean over seeds")
ax.set_xlabel("t (s)")
ax.set_ylabel("porosity of the bed region (-)")
ax.legend()
viz.save(fig, OUT / "porosity_spread.png", overwrite=True)
plt.close(fig)

# %% [markdown]
# ## Throughput: the batch against a loop of single runs
# Both are timed after a warm-up call (compilation apart), on the members as the ensemble
# padded them (one program for the loop too). On a CPU the batch mostly saves the per-call
# overhead and keeps the cores busy; on a GPU it is how a device is filled.

# %%
member = lambda i: jax.tree_util.tree_map(lambda a: a[i], ens.scene)  # noqa: E731
singles = [member(i) for i in range(MEMBERS)]
starts = [jb.initial_state(s, st.q, st.v, st.t) for s, st in zip(singles, states, strict=True)]
jax.block_until_ready(jb.solve(singles[0], starts[0], DURATION, dt, n_saves=N_SAVES).q)


def loop():
    for s, st in zip(singles, starts, strict=True):
        jax.block_until_ready(jb.solve(s, st, DURATION, dt, n_saves=N_SAVES).q)


def batched():
    out = jb.ensemble(scenes, states, DURATION, dt, n_saves=N_SAVES, series=True)
    jax.block_until_ready(out.solution.q)


timings = {}
for name, fn in (("loop of single runs", loop), ("one ensemble", batched)):
    start = time.perf_counter()
    fn()
    timings[name] = time.perf_counter() - start
print(f"{'way':>20} {'wall (s)':>9} {'member-s per s':>15}")
for name, wall in timings.items():
    print(f"{name:>20} {wall:>9.3f} {MEMBERS * DURATION / wall:>15.4f}")
ratio = timings["loop of single runs"] / timings["one ensemble"]
print(f"the ensemble runs {ratio:.2f}x the loop's throughput on {jax.device_count()} device(s)")
