"""The reference check: our MWM and DreamerV2 against the TensorFlow code they follow, term by term.

    bash benchmarks/reference_check/setup_tf.sh                        # once: .venv-tf beside .venv
    git clone https://github.com/younggyoseo/MWM ../MWM                # the MWM authors' code
    git clone https://github.com/danijar/dreamerv2 ../dreamerv2        # DreamerV2's
    python benchmarks/reference_check/run.py --mwm-src ../MWM/mwm --dreamerv2-src ../dreamerv2/dreamerv2
    python benchmarks/reference_check/run.py --algos mwm --mwm-src ../MWM/mwm --sizes tiny \
        --golden tests/data/reference_mwm_tiny.npz                     # and the tests' record
    python benchmarks/reference_check/run.py --table-only              # table.md from the records

For each method and size (``tiny``, ``small``), the authors' side (``authors_side.py``, in the TensorFlow venv)
builds their agent from the config :mod:`sb3_mwm.reference` writes for ours, initialises it, and runs
``--iterations`` updates of the AE (MWM), the world model and the actor-critic on a fixed random batch with
injected draws, in float32. Our side then takes those initial weights, batches and draws and runs the same
updates. Every term is compared: the update metrics (losses, KL, entropies, gradient norms), the RSSM's
embeddings, logits, samples and states over the window, the imagined features, actions, rewards and
lambda-returns, the gradient of every parameter (first and second iteration) and every weight after the
first, second and last iteration. Writes ``records/<method>_<size>.json`` (per term both sides' values or
norms, ``abs_error``, ``rel_error``, and a ``cause`` for each ``rel_error`` above ``1e-4``) and ``table.md``.

``--golden`` also writes the authors' side of that method and size in a compact form, for
``tests/test_reference.py``, which checks our side against it on every commit without TensorFlow.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import subprocess
import tempfile

import numpy as np
import torch

from sb3_mwm.benchmarking import provenance, write_record
from sb3_mwm.reference import (
    ACTION_DIM,
    ALGOS,
    SIZES,
    TOLERANCE,
    authors_config,
    authors_config_dreamerv2,
    check,
    check_config,
)

HERE = pathlib.Path(__file__).resolve().parent
NAMES = {"mwm": "MWM against younggyoseo/MWM", "dreamerv2": "DreamerV2 against danijar/dreamerv2"}


def golden_key(key: str) -> bool:
    """Whether a golden file keeps ``key`` (~4 MB at ``tiny``): the inputs and draws, the first update's
    metrics, intermediate tensors and gradients, the second's metrics and tensors (which its weights made),
    and the last update's metrics and weights."""
    head, _, rest = key.partition("/")
    if not re.fullmatch(r"it\d+", head):
        return True  # weights/init, batch, mae_batch, draws, meta
    iteration, kind = int(head[2:]), rest.split("/")[0]
    return {0: kind != "weights", 1: kind not in ("grads", "weights")}.get(iteration, kind in ("metric", "weights"))


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=ALGOS)
    parser.add_argument("--sizes", nargs="+", default=["tiny", "small"], choices=sorted(SIZES))
    parser.add_argument("--mwm-src", help="the mwm/ folder of a clone of younggyoseo/MWM")
    parser.add_argument("--dreamerv2-src", help="the dreamerv2/ folder of a clone of danijar/dreamerv2")
    parser.add_argument("--tf-python", default=str(HERE.parents[1] / ".venv-tf" / "bin" / "python"))
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0, help="the authors' initialisation, the batch and the draws")
    parser.add_argument("--authors-npz", default=None, help="reuse this authors' record (one run) instead of TF")
    parser.add_argument("--golden", default=None, help="also write the authors' side here, compact (one run)")
    parser.add_argument("--out", default="benchmarks/results/reference_check")
    parser.add_argument("--table-only", action="store_true")
    return parser.parse_args(argv)


def spec_for(algo: str, size: str, iterations: int, seed: int) -> dict:
    """The authors' side's input: which code, its config overrides, the seeds, what to record."""
    config = check_config(size, algo)
    record = sorted({0, 1, iterations - 1} & set(range(iterations)))
    tf_config = authors_config(config, SIZES[size]["ae_batch"]) if algo == "mwm" else authors_config_dreamerv2(config)
    return {
        "code": algo,
        "size": size,
        "tf_config": tf_config,
        "action_dim": ACTION_DIM,
        "weights_seed": seed,
        "batch_seed": seed,
        "noise_seed": seed,
        "iterations": iterations,
        "record": record,
        "grads": [i for i in record if i <= 1],
    }


def run_authors(spec: dict, authors_src: str, tf_python: str, out: pathlib.Path) -> None:
    """The authors' side in its own venv (a subprocess): writes ``out``."""
    if not authors_src or not (pathlib.Path(authors_src) / "agent.py").exists():
        option = "--mwm-src" if spec["code"] == "mwm" else "--dreamerv2-src"
        raise SystemExit(f"{option} must be the folder of the authors' agent.py (see this script's help)")
    if not pathlib.Path(tf_python).exists():
        raise SystemExit(f"no TensorFlow venv at {tf_python}: bash benchmarks/reference_check/setup_tf.sh")
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as file:
        json.dump(spec, file)
    env = {**os.environ, "AUTHORS_SRC": str(pathlib.Path(authors_src).resolve())}
    subprocess.run([tf_python, str(HERE / "authors_side.py"), file.name, str(out)], check=True, env=env)
    os.unlink(file.name)


def family(term: str) -> str:
    """The group a term is tabled in: a metric or intermediate tensor itself; a gradient or weight by its
    network (``autoencoder``, ``world_model.rssm``, ``actor_critic.actor``, ...)."""
    kind, _, name = term.partition("/")
    if kind not in ("grad", "weight"):
        return term
    parts = name.split(".")
    network = parts[0] if parts[0] == "autoencoder" else ".".join(parts[:2])
    return f"{'gradients' if kind == 'grad' else 'weights'} of {network}"


def table(records: list[dict]) -> str:
    """The largest relative error of each term family per size and recorded iteration, then every row above
    the tolerance with its cause."""
    lines = []
    for record in records:
        iterations = sorted({row["iteration"] for row in record["rows"]})
        lines += [
            f"### {NAMES[record.get('algo', 'mwm')]}, `{record['size']}` ({record['parameters']} parameters, "
            f"{record['spec']['iterations']} iterations)",
            "",
            "| term | " + " | ".join(f"rel. error after update {i + 1}" for i in iterations) + " |",
            "|---|" + "---|" * len(iterations),
        ]
        worst: dict[str, dict[int, float]] = {}
        for row in record["rows"]:
            cell = worst.setdefault(family(row["term"]), {})
            cell[row["iteration"]] = max(cell.get(row["iteration"], 0.0), row["rel_error"])
        for name, cells in worst.items():
            lines.append(
                f"| {name} | " + " | ".join(f"{cells[i]:.1e}" if i in cells else "–" for i in iterations) + " |"
            )
        flagged = [row for row in record["rows"] if "cause" in row]
        lines += ["", f"Terms above {TOLERANCE:.0e}: {len(flagged)}."]
        lines += [
            f"- `{r['term']}` after update {r['iteration'] + 1}: {r['rel_error']:.1e} ({r['cause']})" for r in flagged
        ]
        lines.append("")
    return "\n".join(lines)


def write_table(out: pathlib.Path) -> str:
    records = [json.loads(path.read_text()) for path in sorted(out.glob("records/*.json"))]
    if not records:
        raise SystemExit(f"no records/*.json under {out}")
    first = records[0]
    text = "\n".join(
        [
            "# Reference check: our MWM and DreamerV2 against the TensorFlow code they follow",
            "",
            "The same initial weights, batch and random draws on both sides, float32; each row the largest relative "
            "L2 error of its terms (metrics: the value; tensors: the norm of the difference over the authors' norm). "
            f"TensorFlow {first['tf_version']}, torch {first['versions']['torch']}, {first['cpu_model']}. "
            "Rebuild: `python benchmarks/reference_check/run.py --mwm-src <clone of younggyoseo/MWM>/mwm "
            "--dreamerv2-src <clone of danijar/dreamerv2>/dreamerv2` (commands and configs in `records/`).",
            "",
            table(records),
        ]
    )
    (out / "table.md").write_text(text)
    return text


def main(argv=None) -> None:
    args = parse_args(argv)
    out = pathlib.Path(args.out)
    if args.table_only:
        print(write_table(out))
        return
    if (args.golden or args.authors_npz) and len(args.sizes) * len(args.algos) != 1:
        raise SystemExit("--golden and --authors-npz take one method and one size")
    torch.set_num_threads(1)
    record_start = provenance("benchmarks/reference_check/run.py", argv, "cpu", None, "none")
    sources = {"mwm": args.mwm_src, "dreamerv2": args.dreamerv2_src}
    for algo in args.algos:
        for size in args.sizes:
            spec = spec_for(algo, size, args.iterations, args.seed)
            with tempfile.TemporaryDirectory() as folder:
                path = pathlib.Path(args.authors_npz or pathlib.Path(folder) / f"authors_{algo}_{size}.npz")
                if not args.authors_npz:
                    run_authors(spec, sources[algo], args.tf_python, path)
                arrays = dict(np.load(path))
            rows = check(arrays)
            parameters = int(sum(np.asarray(v).size for k, v in arrays.items() if k.startswith("weights/init/")))
            record = {
                "algo": algo,
                "size": size,
                "spec": json.loads(str(arrays["meta/spec"])),
                "tf_version": str(arrays["meta/tf_version"]),
                "parameters": parameters,
                "tolerance": TOLERANCE,
                **record_start,
                "config": check_config(size, algo).__dict__,
                "max_rel_error": max(row["rel_error"] for row in rows),
                "unexplained": [row["term"] for row in rows if row.get("cause") == "unexplained"],
                "rows": rows,
            }
            write_record(out / "records" / f"{algo}_{size}.json", record)
            print(
                f"{algo} {size}: {len(rows)} terms, largest relative error {record['max_rel_error']:.2e}, "
                f"{len(record['unexplained'])} unexplained above {TOLERANCE:.0e}"
            )
            if args.golden:
                golden = {k: v for k, v in arrays.items() if golden_key(k)}
                pathlib.Path(args.golden).parent.mkdir(parents=True, exist_ok=True)
                np.savez_compressed(args.golden, **golden)
                print(f"wrote {args.golden} ({pathlib.Path(args.golden).stat().st_size / 1e6:.1f} MB)")
    print(write_table(out))


if __name__ == "__main__":
    main()
