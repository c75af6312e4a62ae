"""The one configuration: presets, flags made from the fields, the checks, the version rule."""

import argparse
import dataclasses
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from gisnet_jax.config import (SCHEMA_VERSION, SECTIONS, Config, ConfigError, ModelConfig, fields_of, make_config,
                               model_config, resolve)
from gisnet_jax.configs import PRESETS, preset_overrides
from gisnet_jax.errors import ConfigMismatchError

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("model", ["gisnet", "cs_lstm"])
def test_the_paper_preset_is_the_paper_point_by_point(model):
    """gisnet_jax/configs/paper.py's list, each point against the resolved configuration."""
    c = resolve("paper", model)
    m, d, t = c.model, c.data, c.train
    assert c.model.name == model and c.preset == "paper"
    # positions alone, into one encoder shared by the target and its neighbours
    assert m.enc_input == "position" and m.nbr_encoder == "shared"
    # CS-LSTM's social conv: windows summed
    assert m.social == "conv" and m.social_norm == "sum"
    # batch norm and dropout on the fused encoding, every weight drawn alike
    assert m.fuse_norm == "batch" and m.dropout > 0 and m.nbr_fuse_init == "lecun"
    # summed displacements, one deterministic head, no augmentation
    assert m.output == "displacement" and m.head == "deterministic" and m.augment == "none"
    assert m.hist_noise_ft == 0 and m.nbr_dropout == 0 and not m.branch_norm and not m.gcn_cell_embed
    # Adam at a constant 1e-3, every step alike, the raw parameters evaluated
    assert (t.lr, t.schedule, t.weight_decay, t.ema, t.step_weight_power) == (1e-3, "constant", 0.0, 0.0, 0.0)
    # the reference's neighbour rule
    assert d.neighbours == "split"
    if model == "gisnet":  # the star graph of the grid's vehicles, D^-1/2 (A+I) D^-1/2, two layers of 64
        assert m.use_info and m.graph == "star" and m.gcn_norm == "symmetric" and m.gcn_readout == "node"
        assert (m.gcn_layers, m.gcn_width) == (2, 64) and c.graph_ahead() is None and c.protocol().graph_ahead_ft is None
    else:
        assert not m.use_info
    # the same budget as the default preset, so the two compare at one budget
    assert (t.max_steps, t.batch_size) == (resolve().train.max_steps, resolve().train.batch_size)


def test_the_default_preset_is_the_dataclass_defaults_and_differs_from_the_paper():
    assert preset_overrides("default") == {}
    assert resolve() == Config() and make_config() == Config()
    paper = resolve("paper")
    differ = {k for k, v in resolve().flat().items() if paper.flat()[k] != v}
    assert differ == {"model.enc_input", "model.nbr_encoder", "model.social_norm", "model.gcn_norm", "model.output",
                      "model.nbr_fuse_init", "data.graph_ahead_ft", "data.neighbours", "train.lr", "train.schedule",
                      "train.warmup_steps", "train.ema", "train.step_weight_power"}
    # a preset applies to every model; a model's architecture comes on top of it
    for name in ("v_lstm", "s_lstm", "nls_lstm"):
        assert resolve("paper", name).train.lr == 1e-3 and not resolve("paper", name).model.use_info


def test_presets_have_a_docstring_with_their_command():
    from gisnet_jax import configs

    for name in PRESETS:
        doc = __import__(f"gisnet_jax.configs.{name}", fromlist=["x"]).__doc__
        assert doc and "python -m experiments.train_ngsim" in doc and "Time" in doc, name
        for key in preset_overrides(name):  # every key is a field
            section, field = key.split(".")
            assert field in {f.name for f in dataclasses.fields(SECTIONS[section])}, key
    assert configs.PRESETS == ("default", "paper", "smoke")


def _parser(script: str) -> argparse.ArgumentParser:
    import importlib

    return importlib.import_module(f"experiments.{script}").build_parser()


def test_every_field_has_a_flag_with_help_and_every_flag_a_field():
    p = _parser("train_ngsim")
    by_dest = {}
    for action in p._actions:
        for opt in action.option_strings:
            by_dest.setdefault(action.dest, []).append(opt)
    for section, f in fields_of():
        key = f"{section}.{f.name}"
        assert f"--{key}" in by_dest.get(key, []), key
        assert len(f.metadata["help"]) > 10, key  # help text of its own
        if f.metadata.get("flag"):
            assert f.metadata["flag"] in by_dest[key], key
    script_flags = {"help", "help_all", "workdir", "no_progress", "preset", "devices", "coordinator",
                    "num_processes", "process_id", "process_timeout"}
    fields = {f"{s}.{f.name}" for s, f in fields_of()}
    assert set(by_dest) - fields == script_flags  # every other flag is a field's
    short = [f.metadata["flag"] for _, f in fields_of() if f.metadata.get("flag")]
    assert len(short) == len(set(short))


def test_the_help_fits_in_80_lines_and_docs_cli_is_what_the_command_writes():
    r = subprocess.run([sys.executable, "-m", "experiments.train_ngsim", "--help"], capture_output=True, text=True,
                       cwd=ROOT, env={"COLUMNS": "80", "PATH": ""})
    assert r.returncode == 0 and len(r.stdout.splitlines()) <= 80, len(r.stdout.splitlines())
    from experiments.write_docs import cli_reference

    assert (ROOT / "docs" / "cli.md").read_text() == cli_reference(), "run: python -m experiments.write_docs"
    # the full reference names every field's flag
    text = cli_reference()
    assert all(f"--{s}.{f.name}" in text for s, f in fields_of())


def test_dotted_and_short_flags_set_the_same_field_and_the_preset_comes_first():
    from gisnet_jax.cli import config_from_args

    cfg = lambda *argv: config_from_args(_parser("train_ngsim").parse_args(list(argv)))
    assert cfg("--model.gcn_norm", "symmetric").model.gcn_norm == "symmetric"
    assert cfg("--lr", "2e-3") == cfg("--train.lr", "2e-3")
    assert cfg("--preset", "paper", "--lr", "2e-3").train.lr == 2e-3  # a flag overrides the preset
    assert cfg("--preset", "paper", "--model", "cs_lstm") == resolve("paper", "cs_lstm")
    assert cfg("--x-info", "off").model.use_info is False and cfg("--model.branch_norm", "on").model.branch_norm
    assert cfg("--model.pos_scale_ft", "5", "50").model.pos_scale_ft == (5.0, 50.0)
    assert cfg("--epochs", "2").train.max_steps is None  # --epochs alone sets the budget
    assert cfg("--max-steps", "none", "--epochs", "2").train.epochs == 2.0
    with pytest.raises(SystemExit):
        _parser("train_ngsim").parse_args(["--model.gcn_norm", "row"])
    with pytest.raises(SystemExit):  # no abbreviation reaches another flag
        _parser("train_ngsim").parse_args(["--model.gcn_nor", "mean"])


@pytest.mark.parametrize("kw, message", [
    (dict(output="velocity"), "--model.output: unknown value 'velocity'; valid: displacement, position"),
    (dict(dropout=1.0), r"--model.dropout must be in \[0, 1\), not 1.0"),
    (dict(graph_ahead_ft=60.0), "--graph-ahead must be 0 or more than the grid's 90 ft, not 60.0"),
    (dict(batch_size=0), "--batch-size must be more than 0"),
    (dict(maneuvers=True), "maneuvers needs the Gaussian head"),
    (dict(nll_beta=0.5), "--train.nll_beta weighs the NLL, so it needs --head gaussian"),
    (dict(use_traj=False, social="none", use_info=False), "at least one of x_traj, x_social and x_info"),
    (dict(gcn_cell_embed=True), "no cell for --model.gcn_cell_embed"),
    (dict(model="transformer"), "unknown model 'transformer'; valid models: cv, v_lstm"),
    (dict(nonsense=1), "unknown config field 'nonsense'"),
])
def test_bad_values_are_refused_with_the_flag_named(kw, message):
    with pytest.raises(ConfigError, match=message):
        make_config(**kw)


def test_a_switch_that_changes_nothing_is_recorded_at_one_value():
    """The moot rules: two configurations that compute the same thing are one run."""
    for name in ("cs_lstm", "v_lstm", "cv"):  # no x_info: nothing to silence, no propagation, no reach
        m = model_config(name)
        assert m.nbr_fuse_init == "lecun" and m.gcn_norm == "symmetric" and m.gcn_readout == "node"
        assert make_config(model=name).data.graph_ahead_ft == 0.0
        assert make_config(model=name).run_name() == make_config(model=name, graph_ahead_ft=0.0).run_name()
    assert model_config("v_lstm").enc_input == "position_target_velocity"  # no neighbour rows
    assert model_config("v_lstm").nbr_encoder == "shared" and model_config("v_lstm").social_norm == "sum"
    assert model_config("gisnet", graph="full").gcn_norm == "symmetric"
    assert model_config("gisnet", nbr_encoder="shared", gcn_target_encoder="neighbour").gcn_target_encoder == "target"
    # a moot value does not stick: the field is resolved again when it matters
    assert make_config(maneuvers=True, head="gaussian").model.maneuver_branches == "labelled_and_likeliest"
    assert make_config(model="cs_lstm").replace(model="gisnet") == make_config()
    assert make_config().model.gcn_norm == "mean" and make_config().graph_ahead() == 200.0


def test_the_run_name_is_a_hash_of_the_resolved_configuration_and_the_version(monkeypatch):
    import gisnet_jax.config as config

    name = make_config().run_name()
    assert re.fullmatch(r"gisnet-[0-9a-f]{8}", name)
    assert make_config(lr=4e-3).run_name() == name != make_config(lr=1e-3).run_name()
    assert make_config(max_steps=99).run_name() == name  # the budget is left out: a larger one extends the run
    assert resolve("paper").run_name() != name
    monkeypatch.setattr(config, "SCHEMA_VERSION", SCHEMA_VERSION + 1)
    assert make_config().run_name() != name


def test_a_workdir_of_another_version_is_refused_with_one_line(tmp_path):
    import gisnet_jax.training.workdir as wdmod
    from gisnet_jax.data.batching import BatchSpec

    old = {"config": {"model": "gisnet", "lr": None}, "model_config": {}, "git_commit": "56602e1"}
    (tmp_path / "config.json").write_text(json.dumps(old))
    message = (f"{tmp_path} was written by configuration version 0 (commit 56602e1); this is version "
               f"{SCHEMA_VERSION}: train again in another --workdir, or check out that commit to resume or rescore it")
    with pytest.raises(ConfigMismatchError) as e:
        wdmod.check_workdir_config(tmp_path, make_config())
    assert str(e.value) == message and "\n" not in message
    with pytest.raises(ConfigMismatchError, match="configuration version 0"):
        wdmod.load_run_config(tmp_path)
    r = subprocess.run([sys.executable, "-m", "experiments.train_ngsim", "--workdir", str(tmp_path), "--no-progress"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2 and r.stderr == f"error: {message}\n", r.stderr
    # the current version resumes; another option is refused with its flag named
    wdmod.write_run_config(tmp_path, make_config(), "test data", BatchSpec(8, 64))
    assert wdmod.check_workdir_config(tmp_path, make_config()) == "resume"
    with pytest.raises(ConfigMismatchError, match=r"--model.gcn_norm: 'mean' there, 'symmetric' now"):
        wdmod.check_workdir_config(tmp_path, make_config(gcn_norm="symmetric"))
    assert wdmod.check_workdir_config(tmp_path, make_config(max_steps=3000)) == "extend"


def test_config_json_round_trips_and_refuses_unknown_fields():
    for preset in PRESETS:
        for name in ("cv", "cs_lstm", "gisnet"):
            c = resolve(preset, name)
            assert Config.from_dict(json.loads(json.dumps(c.to_dict()))) == c
    d = make_config().to_dict()
    d["model"]["batch_norm"] = True
    with pytest.raises(ConfigError, match="unknown model field"):
        Config.from_dict(d)


def test_model_config_is_not_defined_in_the_model_file():
    import gisnet_jax.models.gisnet as gisnet

    assert gisnet.ModelConfig is ModelConfig and ModelConfig.__module__ == "gisnet_jax.config"
    assert "class ModelConfig" not in (ROOT / "gisnet_jax" / "models" / "gisnet.py").read_text()


@pytest.mark.slow
def test_the_smoke_preset_trains_end_to_end(tmp_path):
    """--preset smoke: generation, preparation, 4 steps, evaluation and the results, by the command."""
    r = subprocess.run([sys.executable, "-m", "experiments.train_ngsim", "--preset", "smoke", "--no-progress",
                        "--workdir", str(tmp_path / "run")], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["config"]["preset"] == "smoke" and saved["config"]["train"]["max_steps"] == 4
    assert Config.from_dict(saved["config"]) == resolve("smoke")
    res = json.loads((tmp_path / "run" / "results.json").read_text())
    assert res["train_steps"] == 4 and len(res["rmse_m"]) == 5 and res["options"]["preset"] == "smoke"
