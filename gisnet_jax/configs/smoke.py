"""The default recipe at a size that runs in seconds: for tests and for checking an install.

    python -m experiments.train_ngsim --preset smoke

Four training steps of 16 scenes on half a simulated minute of the synthetic default,
validated every two. Its numbers mean nothing; it only shows that every stage runs.
Time on the 2-core CPU machine: under a minute, most of it compiling (tests/test_config.py
runs this command).
"""

OVERRIDES = {
    "data.synthetic_minutes": 0.5,
    "train.max_steps": 4,
    "train.batch_size": 16,
    "train.eval_every": 2,
    "train.eval_batches": 1,
    "train.eval_batch_size": 64,
    "train.bn_batches": 1,
}
