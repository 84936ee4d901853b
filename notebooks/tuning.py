# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       format_name: percent
# ---

# %% [markdown]
# # Tuning a vibration by gradients, beside a grid search
#
# The compaction objective `J(f, A)`: the change of the bed's centre-of-gravity height (m)
# over a short vertical vibration of the base at frequency `f` (Hz) and amplitude `A` (m),
# averaged over the last saves (lower is more compaction). It is differentiable; this
# notebook takes its gradient, checks whether that gradient says anything about `J` at the
# scale an optimiser moves on (a granular bed is chaotic), tunes `(f, A)` with an optax
# optimiser within a machine's limits, and compares the result with a grid search of the
# same objective.
# Runs as plain Python (`python notebooks/tuning.py`) or as a notebook through jupytext.
# `JAXBALLAST_SMOKE=1` runs it tiny (the tests do); `JAXBALLAST_OUT` picks the output folder
# (default `runs/tuning`).

# %%
import os
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # gradients are checked in float64

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jaxballast as jb  # noqa: E402
from jaxballast import viz  # noqa: E402
from jaxballast.scenes import FillSpec, fill, fill_scene  # noqa: E402

SMOKE = os.environ.get("JAXBALLAST_SMOKE", "0") == "1"
OUT = Path(os.environ.get("JAXBALLAST_OUT", "runs/tuning"))
N_GRAINS, GRID, ITERATIONS = (6, 3, 2) if SMOKE else (12, 7, 10)
DT, HORIZON = 5e-5, 0.05  # s: the step and the vibration's duration
BOUNDS = jb.TuneBounds(frequency=(20.0, 50.0), amplitude=(1e-4, 1e-3), max_peak_acceleration=3.0)
START = (35.0, 5e-4)  # Hz, m

# %% [markdown]
# ## A settled bed and the objective
# The bed is poured and settled once; every evaluation of `J` starts from the same state
# (common random numbers: differences of `J` are differences of the vibration alone).

# %%
scene, state, _ = fill_scene(FillSpec(n_grains=N_GRAINS, seed=0), jb.Params(friction=0.6))
bed = fill(scene, state, t_max=1.0, accuracy="stable")
scene, state = bed.scene, bed.final


def objective(frequency, amplitude):
    return jb.compaction_objective(
        scene, state, frequency, amplitude, duration=HORIZON, dt=DT, n_saves=10
    )[0]


value, (d_f, d_a) = jax.value_and_grad(objective, argnums=(0, 1))(*START)
print(f"J{START} = {1e3 * float(value):.4f} mm; dJ/df = {1e3 * float(d_f):.4g} mm/Hz, "
      f"dJ/dA = {float(d_a):.4g} mm/mm")  # fmt: skip

# %% [markdown]
# ## Is the gradient informative?
# `gradient_check` compares the gradient with central differences over a step the optimiser
# would take (in the optimiser's unbounded coordinates `u`): a ratio near 1 means the
# gradient predicts the change of `J`; far from 1, negative or not finite means it does not
# (the horizon is too long for this bed: average over beds, shorten it, or step on the
# differences, as `jb.tune(..., check=True)` does).

# %%
u0 = np.asarray(BOUNDS.unbounded(*START))


def in_u(u):
    return objective(*BOUNDS.point(u))


grad_u = jax.grad(in_u)(u0)
ratio, differences = jb.gradient_check(in_u, u0, grad_u, step=0.05)
print(f"gradient check ratio {ratio:.3f} (1 = the gradient predicts the objective's change)")

# %% [markdown]
# ## The grid search
# `J` on a grid over the feasible box: points above the peak-acceleration limit
# `A (2 pi f)^2 <= 3 g` are left out.

# %%
freqs = np.linspace(*BOUNDS.frequency, GRID)
amps = np.linspace(*BOUNDS.amplitude, GRID)
grid, start = [], time.perf_counter()
for f in freqs:
    for a in amps:
        if a <= float(BOUNDS.amplitude_limit(f)) * (1 + 1e-12):
            grid.append((f, a, float(objective(f, a))))
grid, grid_wall = np.array(grid), time.perf_counter() - start
best_grid = grid[np.argmin(grid[:, 2])]
print(f"grid: {len(grid)} evaluations; best J = {1e3 * best_grid[2]:.4f} mm at "
      f"{best_grid[0]:.1f} Hz, {1e3 * best_grid[1]:.3f} mm")  # fmt: skip

# %% [markdown]
# ## Tuning with optax
# `jb.tune` runs an optax optimiser (adam by default) on unbounded coordinates that map into
# the bounds and under the acceleration limit, so every iterate is a point a machine can
# run. With `check=True` each iteration also runs the gradient check and steps on the
# differences when the gradient fails it (four more evaluations per iteration).


# %%
def log(k, step):
    print(f"iteration {k}: {step.frequency:.2f} Hz, {1e3 * step.amplitude:.3f} mm, "
          f"J = {1e3 * step.value:.4f} mm ({step.source}, check {step.agreement:.2f})")  # fmt: skip


start = time.perf_counter()
tuned = jb.tune(objective, BOUNDS, START, n_iter=ITERATIONS, check=True, log=log)
tune_wall, best = time.perf_counter() - start, tuned.best
# a reverse-mode gradient costs about three runs of the objective (experiments/bench_gradient.py)
runs = f"{ITERATIONS} gradients + {4 * ITERATIONS} runs"
print(f"tuned: {runs}; best J = {1e3 * best.value:.4f} mm at {best.frequency:.1f} Hz, "
      f"{1e3 * best.amplitude:.3f} mm")  # fmt: skip

# %% [markdown]
# ## The path over the grid's map
# Left: the objective along the iterations. Right: the iterates in the (frequency,
# amplitude) plane over the grid values, with the bounds and the acceleration limit.

# %%
fig = viz.plot_tuning(tuned.path, BOUNDS)
ax = fig.axes[1]
points = ax.scatter(grid[:, 0], 1e3 * grid[:, 1], c=1e3 * grid[:, 2], cmap="viridis_r",
                    s=60, zorder=0)  # fmt: skip
fig.colorbar(points, ax=ax, label="grid J (mm)")
viz.save(fig, OUT / "tuning.png", overwrite=True)
plt.close(fig)
print(f"{'method':>6} {'simulations':>26} {'wall (s)':>9} {'best J (mm)':>12}")
print(f"{'grid':>6} {f'{len(grid)} runs':>26} {grid_wall:>9.1f} {1e3 * best_grid[2]:>12.4f}")
print(f"{'tune':>6} {runs:>26} {tune_wall:>9.1f} {1e3 * best.value:>12.4f}")
