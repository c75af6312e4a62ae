"""Times the test suite's two tiers and writes the figures that README states.

    python -m experiments.time_tests --json results/tests.json   # the full suite, then -m "not slow"
    python -m experiments.time_tests --json results/tests.json --tiers not_slow   # that tier again
    python -m experiments.write_docs                               # puts them in README

Each tier runs as README says (`python -m pytest -n 2`, and with `-m "not slow"`), in a child
process, on this machine; a tier that fails stops the command before anything is written.
The tests share XLA's persistent compilation cache (tests/conftest.py): the first tier runs with
an empty one, as on a fresh machine (CI), and the next with what the first left, as a repeat run
has it; the JSON says which. Run it on a machine with nothing else running: the figures are wall
times.
"""

import argparse
import json
import os
import platform
import re
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from gisnet_jax.cli import run_cli
from gisnet_jax.errors import GisnetError
from gisnet_jax.io import write_atomic_text

TIERS = {"full": [], "not_slow": ["-m", "not slow"]}


def counts(summary: str) -> dict:
    """{"passed": n, "skipped": n, ...} of pytest's last line ("12 passed, 1 skipped in 3.2s")."""
    return {k: int(n) for n, k in re.findall(r"(\d+) (passed|failed|skipped|errors?|xfailed|xpassed)", summary)}


def run_tier(name: str, workers: int, log: Path | None = None, env: dict | None = None) -> dict:
    """Runs one tier; pytest's output (with the 20 slowest tests) goes to `log` where given."""
    # no -q: pyproject's addopts has one, and a second hides the summary line that is counted
    cmd = [sys.executable, "-m", "pytest", "-n", str(workers), "--durations=20", *TIERS[name]]
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    seconds = time.perf_counter() - t
    if log is not None:
        write_atomic_text(log, r.stdout + r.stderr)
    summaries = [line for line in r.stdout.splitlines() if re.search(r"\d+ (passed|failed)", line)]
    last = summaries[-1] if summaries else (r.stdout.strip().splitlines() or [""])[-1]
    got = counts(last)
    if r.returncode != 0 or not got.get("passed") or got.get("failed") or got.get("error") or got.get("errors"):
        raise GisnetError(f"tier {name} ({' '.join(cmd[1:])}) did not pass: {last or r.stderr.strip()[-300:]}")
    shown = [x for x in cmd[1:] if x != "--durations=20"]
    return {"command": shlex.join(["python", *shown]), "seconds": round(seconds, 1),
            "passed": got.get("passed", 0), "skipped": got.get("skipped", 0)}


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.time_tests", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", default="tests.json", help="write the figures here (default tests.json)")
    p.add_argument("--workers", type=int, default=2, help="pytest-xdist workers, as README's command (default 2)")
    p.add_argument("--logs", metavar="DIR", help="keep each tier's pytest output, with its 20 slowest tests, in "
                                                "DIR/<tier>.log")
    p.add_argument("--tiers", nargs="+", choices=list(TIERS), default=list(TIERS),
                   help="time only these tiers; --json keeps the others' figures from the file it finds (default: "
                        "both)")
    a = p.parse_args(argv)
    out = {"date": time.strftime("%Y-%m-%d"), "machine": f"{platform.machine()}, {os.cpu_count()} cores"}
    kept = [t for t in TIERS if t not in a.tiers]
    if kept:
        old = json.loads(Path(a.json).read_text()) if Path(a.json).exists() else {}
        if any(t not in old for t in kept) or old.get("machine") != out["machine"]:
            raise GisnetError(f"--tiers {' '.join(a.tiers)}: {a.json} holds no figures of {', '.join(kept)} from this "
                              "machine to keep; time every tier")
        out.update({t: old[t] for t in kept}, date=old["date"])
    if a.logs:
        Path(a.logs).mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="gisnet-time-tests-xla-cache-") as cache:
        env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": cache}
        for i, name in enumerate(a.tiers):
            print(f"tier {name}: running", flush=True)
            out[name] = run_tier(name, a.workers, Path(a.logs) / f"{name}.log" if a.logs else None, env)
            out[name]["compilation_cache"] = "empty" if i == 0 else "warm"
            print(f"tier {name}: {out[name]['passed']} passed, {out[name]['skipped']} skipped in "
                  f"{out[name]['seconds'] / 60:.1f} min ({out[name]['compilation_cache']} compilation cache)",
                  flush=True)
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    write_atomic_text(Path(a.json), json.dumps(out, indent=2) + "\n")
    print(f"wrote {a.json}")


if __name__ == "__main__":
    sys.exit(run_cli(main))
