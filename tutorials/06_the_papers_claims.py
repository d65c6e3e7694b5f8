# %% [markdown]
# # Tutorial 06: the paper's claims, checked in simulation (HIL-SERL Table 1(b), Section 5, Eq. 4)
#
# The paper's evidence is comparative. Table 1(b) puts HIL-SERL beside imitation (BC on 200
# demonstrations, HG-DAgger with the same human effort) and beside itself without interventions
# and without demonstrations. Section 5 explains *why* it works: the visited states narrow into a
# "funnel" toward the target, the critic's Q-values become sensitive to the action there
# ("critical states", Eq. 4), and the policy's spread tells reactive from predictive behaviour.
#
# This tutorial
#
# 1. names the five cells of Table 1(b) that minihil runs, as config differences;
# 2. runs a tiny table (one seed, a few hundred transitions per cell) with
#    `python -m minihil.experiments table`'s own function, and prints its results.md;
# 3. puts the paper's numbers, the README's measured table and this tiny table side by side;
# 4. computes Eq. (4) by hand on a critic whose answer we know, then on the tiny run;
# 5. draws one analysis figure (the funnel) and asks what it shows.
#
# The code is in `minihil/experiments.py`, `minihil/hgdagger.py`, `minihil/analysis.py` and
# `minihil/plot.py`. It takes about 15 seconds on a 2-core laptop (10 s, 16 Dec 2026, at load 2);
# MINIHIL_QUICK=1 shrinks everything further.

# %%
import json
import os

import numpy as np

import minihil  # noqa: F401  (headless defaults; import before anything that renders)
from minihil import analysis, experiments

QUICK = os.environ.get("MINIHIL_QUICK") == "1"
OUT = os.environ.get("MINIHIL_TUTORIAL_OUT", "tutorial_out")
os.makedirs(OUT, exist_ok=True)
rng = np.random.default_rng(0)  # the only source of randomness in this tutorial (runs have their seeds)

# %% [markdown]
# ## 1. The cells, as config differences
#
# Every RL cell is one `train.TrainConfig`; they differ in two fields. BC is `--algo bc` on more
# demonstrations; HG-DAgger is its own loop (`minihil/hgdagger.py`): the policy acts, the scripted
# human takes over when the policy is off course, and the policy is retrained by supervised
# learning on the demonstrations and every correction, for as many episodes and intervened steps
# as the HIL-SERL cell had.

# %%
size = dict(task="insert", obs="state", steps=200 if QUICK else 300, eval_trials=5 if QUICK else 10,
            demos=5 if QUICK else 20, bc_demos=10 if QUICK else 20, hidden=32 if QUICK else 64, batch_size=32,
            bc_steps=100 if QUICK else 300, retrain_every=5, checkpoints=3, out=os.path.join(OUT, "table-quick" if QUICK else "table"))
cfg = experiments.TableConfig(**size)
for cell in ("hilserl", "no_itv", "no_demo_no_itv", "bc"):
    t = experiments.cell_train_config(experiments.resolve(cfg), cell, seed=0)
    print(f"{cell:15s} algo={t.algo:4s} demos={t.demos:3d} human={t.human}")
print("hgdagger        matched to", experiments.cell_hgdagger_config(experiments.resolve(cfg), 0).reference)

# %% [markdown]
# ## 2. A tiny table
#
# One seed, a few hundred online transitions per cell, small networks: numbers from a run this
# short say nothing about the methods (the policies have had a hundred updates); the point is the
# machinery. Every cell gets its own run folder; run the cell again and it is skipped, stop it
# half-way and it is resumed from its checkpoint. The full table is the same command with
# `--seeds 0 1 2` and the default size (README, "The paper's claims").

# %%
results = experiments.run_table(cfg, seeds=[0])
print(open(os.path.join(cfg.out, "results.md")).read())
again = [experiments.run_cell(experiments.resolve(cfg), c, 0) for c in experiments.CELLS]
print("second call:", again)
assert again == ["skipped"] * len(experiments.CELLS)

# %% [markdown]
# Expected output: a progress line per cell, the table (seed 0, 16 Dec 2026: every RLPD cell and
# HG-DAgger 0.00, BC 0.30 over 10 trials -- a few hundred updates teach RLPD nothing yet, while
# BC has fitted its 20 demos), and `second call: ['skipped', ...]` five times.

# %% [markdown]
# ## 3. The paper, the README's table, and this one
#
# Paper (Table 1(b), real robot, RAM insertion; success %): HG-DAgger 29, BC 12, HIL-SERL without
# demos and interventions 0, without interventions 48, HIL-SERL 100. The README's measured table
# (`python -m minihil.experiments table --task insert --obs state --seeds 0 1 2`: 6,000 transitions) is
# read below when you have made it (`runs/table-insert-state/results.json` or
# `$MINIHIL_TABLE`); this tiny table's numbers are printed beside it.

# %%
measured = os.environ.get("MINIHIL_TABLE", os.path.join("runs", "table-insert-state", "results.json"))
full = json.load(open(measured)) if os.path.exists(measured) else None
print(f"{'method':28s} {'paper %':>8s} {'README table':>14s} {'this tiny table':>16s}")
for cell in experiments.ORDER:
    c = results["cells"][cell]
    paper = experiments.PAPER_TABLE_1B["insert"][cell]
    big = "-" if full is None else f"{full['cells'][cell]['success_rate']['mean']:.2f}"
    print(f"{c['label']:28s} {paper:8d} {big:>14s} {c['success_rate']['mean']:16.2f}")

# %% [markdown]
# ## 4. Eq. (4) by hand
#
#     Var[Q(s, a)] = E_eps[ (Q(s, a + eps) - E_eps Q(s, a + eps))^2 ],   eps ~ U[-c, c]^A
#
# For a critic linear in the action, Q = s.u + a.w, the noise enters only through eps.w, so the
# variance is (c^2 / 3) * sum(w^2) (the variance of U[-c, c] is c^2 / 3), at every state. The
# paper estimates it with 100 Monte Carlo samples and c = 0.2.

# %%
w = np.array([1.0, -2.0, 0.5])
q_fn = lambda o, a: o.sum(axis=1) + a @ w  # noqa: E731
var, _ = analysis.q_variance(q_fn, np.zeros((4, 2)), np.zeros((4, 3)), rng, c=0.2, samples=100)
print("Monte Carlo (100 samples):", np.round(var, 4), " exact:", round(0.2 ** 2 / 3 * np.sum(w ** 2), 4))
# Expected output: four estimates within roughly 20% of 0.07 (seed 0: 0.0753 0.0714 0.0668 0.0766).

# %% [markdown]
# A state is "critical" when a small change of action changes Q a lot: there the policy's choice
# matters. The paper finds those states in the funnel, with high Q. On the tiny run's critics
# (kept at three checkpoints by the hilserl cell, `train --keep-checkpoints`):

# %%
run = experiments.cell_dir(experiments.resolve(cfg), "hilserl", 0)
report = analysis.analyse(run, out=os.path.join(OUT, "analysis"), states=50 if QUICK else 200, tries=2 if QUICK else 10)
for c in report.get("critical_states", {}).get("checkpoints", []):
    if c is not None:
        print(f"checkpoint {c['step']:4d}: mean Var[Q] {c['var_mean']:.2e}, mean Q {c['q_mean']:+.3f}, "
              f"corr(Q, Var) {c['corr_q_var'] if c['corr_q_var'] is None else round(c['corr_q_var'], 2)}")

# %% [markdown]
# Expected output: three checkpoints (100, 200, 300) with a mean Var[Q] of order 1e-4 and a mean Q
# that rises from below 0 towards +0.2 (seed 0: 1.4e-4, 6.6e-5, 6.9e-5; -0.46, +0.17, +0.21;
# corr(Q, Var) 0.33, 0.62, 0.28). Critics this young have not found the funnel yet: the README's
# figures from a full run show high variance at high Q near the slot.

# %% [markdown]
# ## 5. The funnel
#
# `funnel.png` holds one heatmap per stage of training, for HIL-SERL and (below) the HG-DAgger run
# matched to it: where the end effector was, relative to the slot. "top 10%" is the share of the
# visits in the busiest tenth of the visited cells: a funnel concentrates its visits.

# %%
for name, stages in report["funnel"]["runs"].items():
    print(name, " ".join(f"steps {s['steps'][0]}-{s['steps'][1]}: top10 {s['top10_share']:.2f}" for s in stages))
print("figure:", os.path.join(OUT, "analysis", "funnel.png"))

# %% [markdown]
# Expected output: a "top10" share per stage for each run, between about 0.25 and 0.65 (seed 0:
# HIL-SERL 0.26, 0.63, 0.31; HG-DAgger 0.58, 0.43, 0.38). With three hundred transitions the
# shares move up and down; the funnel (a share that grows as training goes on) needs a full run.

# %% [markdown]
# ## Questions
#
# 1. In the README's table HG-DAgger does worse than BC on the same demonstrations. Look at the
#    scripted expert in `minihil/human.py`: which of its actions depend on a hidden mode rather than
#    on the state, and what does a mean-squared-error regression learn from two different labels
#    at one state?
# 2. `analysis.q_variance` clips the noisy action to [-1, 1], the range of the actions the critic
#    was trained on (the paper's Eq. (4) does not say). What would the variance of the linear critic be
#    at a = (1, 1, 1)? (Hint: half of the noise is cut away.)
# 3. The paper's flip task had no interventions at all. Why can a person not correct a toss, and
#    what would HG-DAgger then reduce to?
