"""Every command in README's bash blocks runs as written, with tiny budgets and data."""

import itertools
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"

# appended to each script's command line (argparse keeps the last value of a flag)
TINY = {
    "train_ngsim": ["--max-steps", "4", "--batch-size", "16", "--eval-every", "2", "--eval-batches", "1",
                    "--no-progress"],
    "ablation": ["--max-steps", "2", "--batch-size", "16", "--eval-every", "2", "--seeds", "0", "--no-progress"],
    "make_synthetic": ["--minutes", "0.3"],
    "prepare_ngsim": [],
}


def readme_commands() -> list[str]:
    """The command lines of README's bash blocks; the processes of one multi-process run
    (consecutive lines with --coordinator) are one entry, joined by " & "."""
    text = README.read_text()
    lines = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        for line in block.splitlines():
            line = line.split("  #")[0].strip()
            if line and not line.startswith(("pip install", "python -m pytest")):
                if "--coordinator" in line and lines and "--coordinator" in lines[-1]:
                    lines[-1] += " & " + line
                else:
                    lines.append(line)
    return lines


def test_the_readme_has_the_commands_it_promises():
    cmds = readme_commands()
    assert any(c == "python -m experiments.train_ngsim" for c in cmds)  # the Quick start's main job
    assert {c.split()[2] for c in cmds} >= {"experiments.train_ngsim", "experiments.prepare_ngsim",
                                            "experiments.make_synthetic", "experiments.ablation"}
    text = README.read_text()
    assert "pip install -e '.[dev]'" in text and "python -m pytest" in text
    ci = (README.parent / ".ci" / "run").read_text()
    assert "pip install --quiet -e '.[dev]'" in ci and "python -m pytest" in ci


@pytest.mark.parametrize("cmd", readme_commands())
@pytest.mark.slow
def test_readme_command_runs(cmd, synth_dir, tmp_path):
    if " & " in cmd:  # the processes of one run, started together on a free port
        import socket

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        procs = [_start(part.replace("127.0.0.1:7777", f"127.0.0.1:{port}"), synth_dir, tmp_path)
                 for part in cmd.split(" & ")]
        for p in procs:
            out, err = p.communicate(timeout=600)
            assert p.returncode == 0, (cmd, err[-2000:])
        return
    r = _start(cmd, synth_dir, tmp_path)
    out, err = r.communicate(timeout=600)
    assert r.returncode == 0, (cmd, err[-2000:])


def _model_flags(argv) -> list[str]:
    """The options of an ablation command line but its folders, data, variants and seeds."""
    out, skip = [], False
    for a in argv[3:]:
        if a.startswith("--"):
            skip = a in ("--workdir", "--data-dir", "--init-from", "--models", "--seeds")
        if not skip:
            out.append(a)
    return out


def _start(cmd, synth_dir, tmp_path):
    from gisnet_jax.ablation import VARIANTS

    argv = shlex.split(cmd.replace("[", "").replace("]", ""))
    script = argv[2].split(".")[1]
    subst = {"~/ngsim/cache": str(tmp_path / "cache"), "~/ngsim": str(synth_dir), "../shared/ngsim": str(synth_dir),
             "CACHE_DIR": str(tmp_path / "cache2"), "N": "1",
             "DIR": str(tmp_path / "synthetic") if script == "make_synthetic" else str(synth_dir)}
    subst["runs/synthetic-6"] = subst["DIR"]  # the NGSIM-scale synthetic data of README's Results
    argv = [subst.get(a, a) for a in argv]
    if script == "ablation":  # every variant named exists; one of them is trained
        names = list(itertools.takewhile(lambda a: not a.startswith("--"), argv[argv.index("--models") + 1:]))
        assert names and set(names) <= set(VARIANTS), names
        argv += ["--models", "cv", names[-1]]
        if "--init-from" in argv:  # the sweep it starts from, as README's command for it makes one: the same model
            source = ["--workdir", argv[argv.index("--init-from") + 1], "--models", names[-1], "--data-dir", str(synth_dir),
                      *_model_flags(argv)]
            r = subprocess.run([sys.executable, "-m", "experiments.ablation", *source, *TINY["ablation"]],
                               capture_output=True, text=True, cwd=tmp_path)
            assert r.returncode == 0, r.stderr[-2000:]
    if script in ("train_ngsim", "ablation") and "--data-dir" not in argv:
        argv += ["--data-dir", str(synth_dir)]
    argv = [sys.executable if a == "python" else a for a in argv] + TINY[script]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
