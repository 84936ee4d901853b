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
# The compaction objective `J(f, A)`: the change of the beds' centre-of-gravity height (m)
# after a short vertical vibration of the base at frequency `f` (Hz) and amplitude `A` (m),
# ramped up and down, followed by a rest with the base still; `J` averages the last saves,
# which then lie in the rest, so it measures the bed come back to rest (lower is more
# compaction). A single bed is chaotic, so `J` is the mean over a few beds (seeds), one
# vmapped program. This notebook takes the gradient, checks whether it says anything about
# `J` at the scale an optimiser moves on, tunes `(f, A)` with an optax optimiser within a
# machine's limits (a coarse global start first, then forward-mode steps), and compares the
# result with a grid search of the same objective, both judged on held-out beds. It is the
# setting `experiments/tune_vs_grid.py --rest` validated (`experiments/README.md`).
# Runs as plain Python (`python notebooks/tuning.py`) or as a notebook through jupytext.
# `JAXBALLAST_SMOKE=1` runs it tiny (the tests do); `JAXBALLAST_OUT` picks the output folder
# (default `runs/tuning`).

# %%
import math
import os
import time
from pathlib import Path

import diffrax
import jax

jax.config.update("jax_enable_x64", True)  # gradients are checked in float64

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jaxballast as jb  # noqa: E402
from jaxballast import viz  # noqa: E402
from jaxballast._tune import forward_value_and_grad  # noqa: E402
from jaxballast.scenes import FillSpec, fill_members  # noqa: E402

SMOKE = os.environ.get("JAXBALLAST_SMOKE", "0") == "1"
OUT = Path(os.environ.get("JAXBALLAST_OUT", "runs/tuning"))
# grains per bed, training beds, held-out beds, grid points per axis, global start, steps
N_GRAINS, TRAIN, HELD_OUT, GRID, STARTS, ITERATIONS = (
    (4, 2, 2, 3, 2, 1) if SMOKE else (12, 4, 4, 5, 3, 3)
)
FILL_TIME = 0.3 if SMOKE else 2.0  # s: the longest a bed is poured and settled for
DT = 5e-5  # s
# s: the vibration, its ramps, the rest after it
HORIZON, RAMP, REST = (0.02, 0.005, 0.01) if SMOKE else (0.05, 0.01, 0.05)
BOUNDS = jb.TuneBounds(frequency=(20.0, 50.0), amplitude=(1e-4, 1e-3), max_peak_acceleration=3.0)
START = (35.0, 5e-4)  # Hz, m

# %% [markdown]
# ## Settled beds and the objective
# One bed per seed, poured and settled once into the first bed's box; every evaluation of
# `J` starts from the same states (common random numbers: differences of `J` are differences
# of the vibration alone). The first beds train, the others are held out to judge the
# results on beds the search never saw.

# %%
seeds = list(range(TRAIN + HELD_OUT))
stacked = jb.stack_members(*fill_members(FillSpec(n_grains=N_GRAINS), seeds, jb.Params(),
                                         t_max=FILL_TIME, accuracy="stable"))  # fmt: skip


def beds(index):
    return jax.tree_util.tree_map(lambda a: a[np.asarray(index)], stacked)


train, held_out = beds(range(TRAIN)), beds(range(TRAIN, len(seeds)))
# forward mode: no stored trajectory, one jvp per parameter (two here)
SETTINGS = dict(duration=HORIZON, ramp=RAMP, rest=REST, dt=DT, n_saves=20,
                adjoint=diffrax.ForwardMode())  # fmt: skip


def objective(frequency, amplitude, on=train):
    """The mean of `J` over the beds `on` (m)."""
    return jb.ensemble_objective(*on, frequency, amplitude, **SETTINGS)[0]


def per_bed(frequency, amplitude, on):
    """`J` of each bed of `on` (m)."""
    return np.asarray(jb.ensemble_objective(*on, frequency, amplitude, **SETTINGS)[1])


value_and_grad = forward_value_and_grad(lambda u: objective(u[0], u[1]))
value, (d_f, d_a) = value_and_grad(np.array(START))
print(f"J{START} = {1e3 * float(value):.4f} mm; dJ/df = {1e3 * float(d_f):.4g} mm/Hz, "
      f"dJ/dA = {float(d_a):.4g} mm/mm")  # fmt: skip

# %% [markdown]
# ## Is the gradient informative?
# `gradient_check` compares the gradient with central differences over a step the optimiser
# would take (in the optimiser's unbounded coordinates `u`): a ratio near 1 means the
# gradient predicts the change of `J`; far from 1, negative or not finite means it does not
# (the horizon is too long for these beds: average over more beds, shorten it, or step on
# the differences, as `jb.tune(..., check=True)` does). Over a horizon past a vibration
# period `J` is rugged at the scale of the bounds, which is why the tuning below starts
# from a coarse look at the whole feasible set.

# %%
u0 = np.asarray(BOUNDS.unbounded(*START))


def in_u(u):
    return objective(*BOUNDS.point(u))


_, grad_u = forward_value_and_grad(in_u)(u0)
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
# run. `starts=n` first evaluates `J` at `n x n` points spread over the feasible set (values
# only) and starts from the best of them and `START`; the forward-mode steps then refine it.
# (`check=True` would also run the gradient check at every iteration and step on the
# differences when the gradient fails it, four more evaluations per iteration.)


# %%
def log(k, step):
    print(f"iteration {k}: {step.frequency:.2f} Hz, {1e3 * step.amplitude:.3f} mm, "
          f"J = {1e3 * step.value:.4f} mm ({step.source})")  # fmt: skip


start = time.perf_counter()
tuned = jb.tune(objective, BOUNDS, START, n_iter=ITERATIONS, starts=STARTS, mode="forward",
                log=log)  # fmt: skip
tune_wall, best = time.perf_counter() - start, tuned.best
print(f"tuned: {tuned.evaluations} evaluations ({len(tuned.starts)} start points, "
      f"{ITERATIONS} forward-mode steps); best J = {1e3 * best.value:.4f} mm at "
      f"{best.frequency:.1f} Hz, {1e3 * best.amplitude:.3f} mm")  # fmt: skip

# %% [markdown]
# ## Judged on the held-out beds
# The grid's best point and the tuned point, each run on the beds neither search saw: the
# tuning passes when its point is within the held-out beds' spread (the standard error of
# their mean at the grid's point) of the grid's, with fewer evaluations.

# %%
held_grid = per_bed(best_grid[0], best_grid[1], held_out)
held_tuned = per_bed(best.frequency, best.amplitude, held_out)
sem = float(np.std(held_grid, ddof=1) / math.sqrt(len(held_grid)))
gap = (held_tuned.mean() - held_grid.mean()) / sem if sem > 0 else float("nan")
print(f"{'method':>6} {'evaluations':>12} {'wall (s)':>9} {'train J (mm)':>13} "
      f"{'held-out J (mm)':>16}")  # fmt: skip
print(f"{'grid':>6} {len(grid):>12} {grid_wall:>9.1f} {1e3 * best_grid[2]:>13.4f} "
      f"{1e3 * held_grid.mean():>16.4f}")  # fmt: skip
print(f"{'tune':>6} {tuned.evaluations:>12} {tune_wall:>9.1f} {1e3 * best.value:>13.4f} "
      f"{1e3 * held_tuned.mean():>16.4f}")  # fmt: skip
print(f"tuned minus grid on the held-out beds: {gap:+.2f} standard errors "
      f"({1e3 * sem:.4f} mm)")  # fmt: skip

# %% [markdown]
# ## The path over the grid's map
# Left: the objective along the iterations. Right: the iterates in the (frequency,
# amplitude) plane over the grid values (squares) and the global start's points (open
# diamonds), with the bounds and the acceleration limit.

# %%
fig = viz.plot_tuning(tuned.path, BOUNDS)
ax = fig.axes[1]
points = ax.scatter(grid[:, 0], 1e3 * grid[:, 1], c=1e3 * grid[:, 2], cmap="viridis",
                    marker="s", s=70, zorder=0)  # fmt: skip
ax.scatter([s.frequency for s in tuned.starts], [1e3 * s.amplitude for s in tuned.starts],
           facecolors="none", edgecolors="k", marker="D", s=50, label="start points")  # fmt: skip
ax.legend(fontsize=8)
fig.colorbar(points, ax=ax, label="grid J (mm)")
fig.tight_layout()  # again, with the colour bar
viz.save(fig, OUT / "tuning.png", overwrite=True)
plt.close(fig)
