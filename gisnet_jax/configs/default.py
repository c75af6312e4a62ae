"""The project's recipe: GISNet as the paper draws it, trained as measured best here.

    python -m experiments.train_ngsim                       # the embedded synthetic default
    python -m experiments.train_ngsim --data-dir ~/ngsim    # your NGSIM copy

It departs from the paper where a 3-seed measurement on held-out vehicles said so
(docs/recipe.md): a separate LSTM for the neighbours, the graph reaching 200 ft ahead of the
grid with the mean propagation, averaged conv windows, the neighbours' velocity relative to
the target's, a decoder that corrects the constant-velocity extrapolation, x_info's fuse rows
starting at zero, Adam on a 4e-3 cosine schedule with a parameter average, and loss weights
that fall with the horizon. Every field is the dataclass default of `gisnet_jax.config`.

Time on the 2-core CPU machine: 3 min 31 s for gisnet on the synthetic default, with the
machine to itself (2026-12-21, docs/recipe.md, entry 27). Expected result: docs/results.md, the rows
without a preset suffix.
"""

OVERRIDES: dict = {}
