"""EP2P-Loc with the paper's geometry-only input on the synthetic indoor benchmark (no download).

The benchmark protocol (areas, splits, visible distance, budgets, schedule) that the main job,
experiments/synthetic_view.py, starts from; this file is the geometry-only reference beside it.

    python -m ep2p_jax.train experiments/synthetic.py --workdir runs/synthetic

Generates the `default` synthetic benchmark in data/synthetic_default when it is missing
(5 areas: 4 for training, 1 unseen for testing; 128x128 images, 4,096-point submaps; a few
minutes on a 2-core CPU), trains, then builds the database of the unseen area, localizes its
queries and prints the results table (runs/synthetic/eval/results.md; `eval.after_training`).
Expected on a 2-core CPU (measured, README "Results"): 16-20 minutes end to end with the
data present (600 steps of batch 4 in ~14-18 min, 1.2-1.7 s per step, then 70 held-out queries
at ~85 ms), plus 3-6 minutes of generation the first time, ~6 GB of memory. Expected result
today: only partly trained — held-out global recall@1 / @25 about 24 / 91 %, but the patch
classifier stays at the always-"not in image" baseline (the best patch of in-image points is
right 3.5-5 % of the time against 1.6 % chance), so recall is 0 (issue #15: docs/training-notes.md "Main job",
docs/probes.md). With `--config.model.point.colour_features=True` (a benchmark generated since
format 2 has the colours) the same run reaches 7-8 % on held-out pairs after 1,000-2,000 steps.
The paper's ablations on the same run:

    python -m ep2p_jax.evaluate experiments/synthetic.py --workdir runs/synthetic --ablations
"""

from ep2p_jax import config as config_lib


def get_config():
    config = config_lib.base_config("synthetic")
    config.data.root = "data/synthetic_default"
    config.data.synthetic_preset = "default"
    config.data.visible_distance = 10.0  # indoor synthetic areas, like 2D-3D-S (docs/design.md 4)
    # all 509 images of the 4 training areas, not only their 218 _train lines: the _test lines of
    # training areas are never queries or database, and from scratch the network needs every view
    config.data.train_splits = ("train", "test")
    config.loss.pixel_points = 128  # points per image in the pixel triplet
    config.loss.kl_points = 96  # correspondences per image in the KL term
    config.loss.kl_samples = 128  # Monte-Carlo samples (EPro-PnP's lower setting)
    config.train.num_steps = 600  # measured to fit the 20-minute CPU budget (README)
    # 3x the paper's 1e-4 after a 50-step warm-up: 600 steps instead of the paper's tens of
    # epochs (1e-4 barely moved the patch loss in 150 steps; 1e-3 collapsed the descriptors).
    config.train.learning_rate = 3e-4
    config.train.warmup_steps = 50
    config.train.batch_size = 4  # one item from each of the 4 training areas
    config.train.lr_decay_steps = (450,)  # lr / 10 for the last quarter, as the paper's schedule
    config.train.checkpoint_every = 100
    config.train.log_every = 10
    config.eval.after_training = True  # the main job: database, localization, results table
    return config
