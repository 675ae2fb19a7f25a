"""The embedded benchmark with the levers that localize: colours, the database view, a finer grid.

    python -m ep2p_jax.train experiments/synthetic_view.py --workdir runs/synthetic_view

Generates the `textured` synthetic benchmark in data/synthetic_textured when it is missing (the
`default` preset's scenes with textured materials; 1-4 minutes on a 2-core CPU), trains, then
localizes the unseen area's queries and prints the results table (`eval.after_training`).
Against experiments/synthetic.py (the paper's geometry-only input) this model reads what the map
also holds (docs/training-notes.md, "Main job"; docs/probes.md, sessions 3-8):
- the points' colours (`model.point.colour_features`) and where each point lies in its submap's
  database view (`view_features`), the area's scan rendered into that view through the image encoder
  (`view_image`, `view_image_source="scan"`) and a prior from its place there (`view_prior`);
- how far the view camera was moved toward the query (`view_blend_input`) and which points the scan leaves
  unhidden from it (`view_blend_depth`), read by the visibility logit (`heads.visibility_blend`), with the
  prior sharper near the query's camera (`view_prior_blend_gain`); a share of the training items seen from
  the query's own camera (`loss.render_pose_blend_top_share`), and each held-out pair classified again from
  the localized pose (`eval.reclassify_pairs`);
- training cameras between the database view and the query's (`loss.render_pose_blend`), the
  factorised visibility loss and head (`loss.patch_loss`, `heads.visibility_hidden`);
- 16 x 16 patches of 8 px (two Swin stages) instead of 8 x 8 of 16 px, with the cheaper step that
  pays for them (one FPT block per level, a 3^3 first kernel, classifier hidden width 16);
- localization by the pose search over the patch distributions (`eval.pnp=likelihood`), the only solver
  these distributions localize with, the view prior at half its learned strength (`eval.view_prior_scale`),
  6,000 minimal samples and a floor of 1e-6 on a point's class probability in its score (`eval.search_*`);
- the search's estimate and its 16 best distinct hypotheses (`eval.flow_refine_starts`, among 128:
  `eval.flow_refine_shortlist`, (1 m, 10 deg) apart: `eval.search_distinct_radius`; the search refines only the
  best of them: `eval.flow_refine_start_rounds=0`) refined by optical flow
  between the query and the retrieved submaps' coloured points rendered from each (`eval.flow_refine_rounds`),
  the refined pose whose drawing agrees best with the query kept: estimates within a few degrees become
  precise ones; the winner then goes on for three rounds against the area's whole coloured scan
  (`eval.flow_refine_final_rounds`, `eval.flow_refine_map`), whose sharper drawing moves the flow's fixed point
  from ~1.5 deg to ~0.5 deg off the truth. The render-and-compare rounds (`eval.refine_rounds`) are off: with these candidates they
  moved a query or two per seed, either way, at a third of the localizer's time (docs/probes.md, session 15).
The pixel stage and the KL term stay off (`loss.*_start_step`): on top of this classifier they
did not move localization (docs/probes.md, session 7).
"""

import os

from ep2p_jax import config as config_lib


def get_config():
    # experiments/synthetic.py's settings (benchmark protocol, budgets, schedule shape), then the levers
    config = config_lib.load_config_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "synthetic.py"))
    config.data.root = "data/synthetic_textured"
    config.data.synthetic_preset = "textured"

    point, heads, image = config.model.point, config.model.heads, config.model.image
    point.colour_features = True
    point.view_features = True
    point.view_image = True
    point.view_prior = True
    # the view drawn from the area's dense coloured scan at 2 px cells instead of the submap's own points
    # (docs/probes.md, session 18); the encoder told how far its camera was moved toward the query (t) and
    # which points the scan leaves unhidden from there, the visibility logit reading both, and the view prior
    # 10 ** t times as strong (docs/probes.md, sessions 19-20)
    point.view_image_source = "scan"
    point.view_render_cell = 2
    point.view_blend_input = True
    point.view_blend_depth = True
    point.view_prior_blend_gain = 10.0
    heads.visibility_blend = True
    point.layers = (1, 0, 0, 1, 0, 0, 0, 1)
    point.first_kernel_size = 3
    heads.visibility_hidden = 64
    heads.classifier_hidden = (16,)
    image.depths = (2, 6)
    image.num_heads = (2, 4)
    image.window = 16

    config.loss.patch_loss = "factorised"
    config.loss.render_pose_blend = 1.0
    # 30 % of the training items seen from the query's own camera (t = 1), the case of a right estimate's
    # reclassification (docs/probes.md, session 20)
    config.loss.render_pose_blend_top_share = 0.3
    config.loss.pixel_start_step = 100_000
    config.loss.kl_start_step = 100_000

    # synthetic.py's 600 steps (warm-up 50, lr / 10 at 450) at the learning rate these levers were
    # measured with (docs/probes.md)
    config.train.learning_rate = 1e-3

    config.eval.pnp = "likelihood"
    # the view prior at half its learned strength when localizing: the classification from a camera then
    # leans less on that camera and the rounds move toward the truth (docs/probes.md, session 9: 31 against
    # 22 of 261 queries at (1 m, 5 deg) over three seeds)
    config.eval.view_prior_scale = 0.5
    # the pose search with three times the minimal samples and a harsher floor on the probability of a point
    # at a patch it finds unlikely (docs/probes.md, session 11: 55 against 35 of 324 queries at (1 m, 5 deg)
    # over four benchmark seeds, every seed higher, with the model trained as before)
    config.eval.search_hypotheses = 6000
    config.eval.search_outlier_mass = 1e-6
    # the estimate refined by optical flow against the retrieved submaps' coloured points rendered from it
    # (ep2p_jax/flow_refine.py; docs/probes.md, session 14: over four benchmark seeds, 324 queries, (1 m, 5 deg)
    # 55 -> 107 and (0.25 m, 2 deg) 8 -> 94 end to end, the model trained as before)
    config.eval.flow_refine_rounds = 3
    # the first search's 16 best hypotheses among 128, (1 m, 10 deg) apart, refined by flow beside its estimate (only
    # the best of them refined by the search itself), the refined pose whose drawing agrees best with the query kept,
    # and no render-and-compare rounds (docs/probes.md, sessions 15-16 and 20: 16 rather than 32 for the time budget)
    config.eval.flow_refine_starts = 16
    config.eval.flow_refine_start_rounds = 0
    config.eval.flow_refine_shortlist = 128
    config.eval.search_distinct_radius = (1.0, 10.0)
    # the winner then refined by three more rounds that draw the area's whole coloured scan (<area>/map.npy and
    # map_rgb.npy, ep2p_jax/flow_map.py) instead of the database's sparse points, kept when its drawing agrees better
    # (docs/probes.md, session 16)
    config.eval.flow_refine_final_rounds = 3
    config.eval.flow_refine_map = "area_final"
    # each query's best-covering submap classified again from the localized pose (t = 1) beside the first pass
    # from its database camera: run.json's pair_reclassified_*, a row of the results table
    config.eval.reclassify_pairs = True
    return config
