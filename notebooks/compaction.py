# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       format_name: percent
# ---

# %% [markdown]
# # Compacting a ballast bed by a vibrating base
#
# Runs the shipped scene `box_compaction_vertical.toml` (a box fill, then vertical vibration
# of the base at 35 Hz and 0.5 mm, ramped up and down, then a rest) through the library's
# scene-file runner, and looks at what it gives: each stage's headline metrics, the metric
# series over time, the bed before and after, its local porosity and an animation.
# Runs as plain Python (`python notebooks/compaction.py`) or as a notebook through jupytext.
# `JAXBALLAST_SMOKE=1` runs the same stages tiny (the tests do); `JAXBALLAST_OUT` picks the
# output folder (default `runs/compaction`). The full scene (300 grains) takes several
# minutes on a laptop.

# %%
import math
import os
from pathlib import Path

import jax
import tomllib

jax.config.update("jax_enable_x64", True)  # float64, as the CLI's default

import numpy as np  # noqa: E402

import jaxballast as jb  # noqa: E402
from jaxballast import metrics, scenefile, viz  # noqa: E402

SMOKE = os.environ.get("JAXBALLAST_SMOKE", "0") == "1"
OUT = Path(os.environ.get("JAXBALLAST_OUT", "runs/compaction"))
SCENE = Path(jb.__file__).parent / "scenes" / "examples" / "box_compaction_vertical.toml"

# %% [markdown]
# ## The scene file
# A scene file is TOML: the bed, the contact parameters, the stages and the outputs. It is
# read into plain Python values, checked (an unknown key or a value out of range is an error
# naming it) and turned into typed stages by `scenefile.parse`. For the smoke run the same
# stages are shortened and the bed made tiny.

# %%
doc = tomllib.loads(SCENE.read_text())
if SMOKE:
    doc["bed"]["n_grains"] = 10
    fill_stage, compact_stage = doc["stage"]
    fill_stage.update(t_max=0.3, accuracy="stable")
    compact_stage.update(duration=0.06, ramp=0.01, rest=0.05, accuracy="stable")
    doc["output"]["n_saves"] = 6
scene_file = scenefile.parse(doc, where=SCENE.name)
for stage in scene_file.stages:
    print(stage)

# %% [markdown]
# ## Run the stages
# Each stage starts from the state the last one left. A compaction's headline metrics give
# the settlement (how far the bed surface came down, m) and the porosity before and after.

# %%
results = scenefile.run(scene_file)
for r in results:
    shown = {k: round(v, 6) if isinstance(v, float) else v for k, v in r.metrics.items()}
    print(r.kind, shown)
fill_result, compaction = results
scene, final = compaction.run.scene, compaction.run.final

# %% [markdown]
# ## The metrics over time
# Every stage saved its series (kinetic energy, centre-of-gravity height, speeds, bed height
# and porosity of the bed region, contact counts and forces) at its save times; a dashed
# line marks where the compaction starts.

# %%
names = ("porosity", "bed_height", "cog_height", "kinetic_energy", "max_speed")
times, columns, stage_of = [], {n: [] for n in names}, []
for k, r in enumerate(results, start=1):
    sol = r.run.solution
    reached = np.isfinite(np.asarray(sol.ts))  # a stage that settled early stops saving
    times.append(np.asarray(sol.ts)[reached])
    stage_of.append(np.full(int(reached.sum()), k))
    for n in names:
        columns[n].append(np.asarray(sol.series[n])[reached])
t = np.concatenate(times)
series = {n: np.concatenate(v) for n, v in columns.items()}
fig = viz.plot_series(t, series, stages=np.concatenate(stage_of))
viz.save(fig, OUT / "series.png", overwrite=True)
p_before, p_after = compaction.metrics["porosity_before"], compaction.metrics["porosity"]
print(f"porosity of the bed region: {p_before:.4f} before the compaction, {p_after:.4f} after")

# %% [markdown]
# ## The bed before and after, coloured by speed and by contact force
# The force chains are drawn over the compacted bed: each line joins two grains in contact,
# its width proportional to the force between them.

# %%
before = fill_result.run.final
q0, _ = metrics.bodies(fill_result.run.scene, before)
ax = viz.plot_grains(fill_result.run.scene.shapes, q0, label="")
ax.set_title("after the fill")
viz.save(ax, OUT / "before.png", overwrite=True)
q1, v1 = metrics.bodies(scene, final)
force = metrics.contact_force_per_grain(scene, final)
ax = viz.plot_grains(scene.shapes, q1, force, label="summed contact force (N/m)")
viz.plot_force_chains(metrics.force_chains(scene, final), ax=ax)
ax.set_title("after the compaction")
viz.save(ax, OUT / "after.png", overwrite=True)

# %% [markdown]
# ## Local porosity
# The bed region (between the walls, from the floor to one grain size below the surface)
# cut into windows: where the bed is loose and where it is dense.

# %%
ny, nx = (2, 3) if SMOKE else (4, 8)
for name, sc, st in (("before", fill_result.run.scene, before), ("after", scene, final)):
    region = metrics.bed_region(sc, st)
    grid = metrics.local_porosity(sc, st, nx, ny)
    ax = viz.plot_porosity_map(grid, region)
    ax.set_title(f"local porosity {name} the compaction")
    viz.save(ax, OUT / f"porosity_map_{name}.png", overwrite=True)

# %% [markdown]
# ## Animation of the compaction, grains coloured by speed

# %%
sol = compaction.run.solution
reached = np.isfinite(np.asarray(sol.ts))
ts = np.asarray(sol.ts)[reached]
qs, speeds = [], []
for i in np.flatnonzero(reached):
    state = jb.State(sol.ts[i], sol.q[i], sol.v[i], final.contacts, final.tools)
    q_all, v_all = metrics.bodies(scene, state)
    qs.append(np.asarray(q_all))
    speeds.append(np.hypot(*np.asarray(sol.v[i])[:, :2].T))
path = viz.animate(scene.shapes, np.stack(qs), ts, OUT / "compaction.gif", np.stack(speeds),
                   label="speed (m/s)", overwrite=True)  # fmt: skip
print("wrote", path, "with", len(ts), "frames")
settlement = compaction.metrics["settlement"]
print(f"settlement {1e3 * settlement:.3f} mm; finite: {math.isfinite(settlement)}")
