"""State regression from frozen autoencoder features (the paper's Figure 16, appendix L).

    python benchmarks/probe_states.py --model mwm_push.zip --tasks push pick-place --frames 5000

Freezes the model's autoencoder, collects frames with Meta-World's state (random actions), and fits a
regressor from the AE's unmasked features z^{c,0} to the proprioceptive and object state (hand
position, gripper opening, object positions and orientations: the first 18 dims of the 39-d state),
standardised per dimension. Reports the held-out error on each task (the first one is the task the
AE was trained on, the others are unseen). ``--probe linear`` (ridge regression) or ``mlp`` (an MLP
trained with Adam; its held-out error per epoch is also plotted). Writes probe.csv, probe.md,
probe.json (with versions) and, for the MLP, probe_curves.png to --out.
"""

from __future__ import annotations

import argparse
import pathlib

import gymnasium as gym
import numpy as np
import torch

from sb3_mwm.benchmarking import provenance, write_record
from sb3_mwm.envs import metaworld_env_id
from sb3_mwm.loading import load_model

STATE_DIMS = 18  # hand xyz, gripper, object 1 xyz + quaternion, object 2 xyz + quaternion


def collect(task: str, frames: int, seed: int, episode_length: int, fast_render: bool):
    """(N, 3, 64, 64) uint8 frames and (N, 18) states from random-action episodes."""
    env = gym.make(metaworld_env_id(task), episode_length=episode_length, fast_render=fast_render)
    rng = np.random.default_rng(seed)
    images, states = [], []
    obs, info = env.reset(seed=seed)
    while len(images) < frames:
        images.append(obs.transpose(2, 0, 1))
        states.append(info["state"][:STATE_DIMS])
        obs, _, terminated, truncated, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        if terminated or truncated:
            obs, info = env.reset(seed=int(rng.integers(1 << 30)))
    env.close()
    return np.stack(images), np.stack(states).astype(np.float64)


@torch.no_grad()
def features(model, images: np.ndarray, batch: int = 256) -> np.ndarray:
    """Flattened z^{c,0} (N, 65 * D) of the frozen autoencoder."""
    ae = model.policy.autoencoder.eval()
    out = [
        ae.features(torch.as_tensor(images[i : i + batch], device=model.device)).flatten(1).cpu()
        for i in range(0, len(images), batch)
    ]
    return torch.cat(out).double().numpy()


def ridge(train_x, train_y, test_x, alpha: float) -> np.ndarray:
    """Ridge regression in its dual form (N x N), since features outnumber samples."""
    mean = train_x.mean(0)
    a, b = train_x - mean, test_x - mean
    weights = np.linalg.solve(a @ a.T + alpha * np.eye(len(a)), train_y - train_y.mean(0))
    return b @ (a.T @ weights) + train_y.mean(0)


def mlp_probe(train_x, train_y, test_x, test_y, epochs: int, seed: int) -> tuple[np.ndarray, list[float]]:
    """A 2-layer MLP probe; returns test predictions and the held-out error after each epoch."""
    torch.manual_seed(seed)
    mean, std = train_x.mean(0), train_x.std(0) + 1e-6
    x = torch.tensor((train_x - mean) / std, dtype=torch.float32)
    tx = torch.tensor((test_x - mean) / std, dtype=torch.float32)
    y, ty = torch.tensor(train_y, dtype=torch.float32), torch.tensor(test_y, dtype=torch.float32)
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, y.shape[1]))
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3, weight_decay=1e-4)
    curve = []
    for _ in range(epochs):
        for index in torch.randperm(len(x)).split(128):
            optimizer.zero_grad()
            torch.nn.functional.mse_loss(net(x[index]), y[index]).backward()
            optimizer.step()
        with torch.no_grad():
            curve.append(float(torch.nn.functional.mse_loss(net(tx), ty)))
    with torch.no_grad():
        return net(tx).double().numpy(), curve


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, help="a saved MWM model (its AE is frozen)")
    parser.add_argument("--tasks", nargs="+", default=["push", "pick-place"], help="first = seen task")
    parser.add_argument("--frames", type=int, default=5000, help="frames per task (80 %% train, 20 %% held out)")
    parser.add_argument("--probe", choices=["linear", "mlp"], default="linear")
    parser.add_argument("--alpha", type=float, default=10.0, help="ridge penalty")
    parser.add_argument("--epochs", type=int, default=50, help="MLP epochs")
    parser.add_argument("--episode-length", type=int, default=250)
    parser.add_argument("--fast-render", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="benchmarks/out/probe")
    args = parser.parse_args(argv)
    env = gym.make(metaworld_env_id(args.tasks[0]), episode_length=args.episode_length, fast_render=args.fast_render)
    model = load_model(args.model, env)
    env.close()
    if not hasattr(model.policy, "autoencoder"):
        raise SystemExit("The probe needs an MWM model (it reads the autoencoder's features)")
    started = provenance("benchmarks/probe_states.py", argv, str(model.device), model.config.preset)
    rows, curves = [], {}
    for index, task in enumerate(args.tasks):
        images, states = collect(task, args.frames, args.seed + index, args.episode_length, args.fast_render)
        x = features(model, images)
        split = int(0.8 * len(x))
        varying = states[:split].std(0) > 1e-4  # e.g. a second object that this task does not have
        states = states[:, varying]
        mean, std = states[:split].mean(0), states[:split].std(0)
        y = (states - mean) / std  # standardised: errors are comparable across dimensions and tasks
        if args.probe == "linear":
            prediction = ridge(x[:split], y[:split], x[split:], args.alpha)
        else:
            prediction, curves[task] = mlp_probe(x[:split], y[:split], x[split:], y[split:], args.epochs, args.seed)
        mse = float(np.mean((prediction - y[split:]) ** 2))
        r2 = float(1 - mse / np.mean((y[split:] - y[:split].mean(0)) ** 2))
        rows.append(
            {
                "task": task,
                "seen": index == 0,
                "probe": args.probe,
                "frames": len(x),
                "state_dims": int(varying.sum()),
                "heldout_mse": mse,
                "r2": r2,
            }
        )
        print(f"{task:<16} {'seen' if index == 0 else 'unseen':<7} {args.probe:<7} held-out MSE {mse:.4f}  R2 {r2:.3f}")
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    keys = list(rows[0])
    (out / "probe.csv").write_text(
        "\n".join([",".join(keys)] + [",".join(str(r[k]) for k in keys) for r in rows]) + "\n"
    )
    table = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    table += [
        "| " + " | ".join(f"{r[k]:.4f}" if isinstance(r[k], float) else str(r[k]) for k in keys) + " |" for r in rows
    ]
    (out / "probe.md").write_text("\n".join(table) + "\n")
    record = {
        **started,
        "model": args.model,
        "rows": rows,
        "curves": curves,
    }
    write_record(out / "probe.json", record)
    if curves:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        figure, ax = plt.subplots(figsize=(4.5, 3))
        for task, curve in curves.items():
            ax.plot(range(1, len(curve) + 1), curve, label=task)
        ax.set_xlabel("epoch")
        ax.set_ylabel("held-out MSE (standardised)")
        ax.legend()
        figure.tight_layout()
        figure.savefig(out / "probe_curves.png", dpi=110)
    print(f"Wrote {out / 'probe.csv'}, probe.md and probe.json")


if __name__ == "__main__":
    main()
