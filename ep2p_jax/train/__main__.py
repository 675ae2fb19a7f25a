"""`python -m ep2p_jax.train CONFIG ...`: the main job (ep2p_jax/main_job.py: train, then evaluate)."""

import sys

from ep2p_jax import main_job

sys.exit(main_job.main())
