"""The paper's GISNet, and every baseline as its authors' code trains it (CS-LSTM's for the LSTMs).

    python -m experiments.train_ngsim --preset paper                  # GISNet
    python -m experiments.train_ngsim --preset paper --model cs_lstm  # CS-LSTM

Point by point (tests/test_presets.py checks each against the resolved configuration):
positions alone into one LSTM shared by the target and its neighbours; the social conv's
windows summed, as CS-LSTM's convolution does; the star graph of the grid's vehicles with
the symmetric normalisation D^-1/2 (A+I) D^-1/2 and the target's node as x_info; summed
per-step displacements as the output; batch norm and dropout on the fused encoding, every
weight drawn alike; Adam at a constant 1e-3, every future step alike in the MSE, the raw
parameters evaluated; and the reference's neighbour rule (each sample's own split).

Two things stay as in the default preset: the budget (2,500 steps of 128 scenes, so that
both presets are compared at one budget) and LeakyReLU (CS-LSTM's activation; the paper
names ReLU). Time: at most the default preset's, at the same budget and sizes (one LSTM less,
and no vehicles ahead of the grid). Expected result: docs/results.md, the `-paper` rows.
"""

OVERRIDES = {
    "model.enc_input": "position",
    "model.nbr_encoder": "shared",
    "model.social_norm": "sum",
    "model.graph": "star",
    "model.gcn_norm": "symmetric",
    "model.gcn_readout": "node",
    "model.gcn_layers": 2,
    "model.gcn_width": 64,
    "model.output": "displacement",
    "model.fuse_norm": "batch",
    "model.dropout": 0.1,
    "model.nbr_fuse_init": "lecun",
    "model.maneuver_branches": "labelled",
    "data.graph_ahead_ft": 0.0,
    "data.neighbours": "split",
    "train.lr": 1e-3,
    "train.schedule": "constant",
    "train.warmup_steps": 0,
    "train.weight_decay": 0.0,
    "train.ema": 0.0,
    "train.step_weight_power": 0.0,
}
