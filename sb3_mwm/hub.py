"""Sharing agents on the Hugging Face Hub: package a model (zip, evaluation, replay video, model card),
then upload it; load one back with ``load_from_hub`` and ``MWM.load``.

Everything is written to ``local_dir`` before the upload starts, so that without network (or a token) the
package is on disk and a clear :class:`HubUploadError` says how to upload it later. Needs
``pip install 'sb3-mwm[zoo]'`` (huggingface_hub and huggingface_sb3).
"""

from __future__ import annotations

import datetime
import json
import pathlib
import zipfile

import numpy as np

PAPER = "Seo, Hafner, Liu, Liu, James, Lee, Abbeel, Masked World Models for Visual Control, CoRL 2022"
PAPER_URL = "https://arxiv.org/abs/2206.14244"


class HubUploadError(RuntimeError):
    """The upload failed (no network, no token, ...); the packaged folder is complete on disk."""


def _hub():
    try:
        import huggingface_hub
    except ImportError as error:
        raise ImportError("sharing on the Hub needs huggingface_hub: pip install 'sb3-mwm[zoo]'") from error
    return huggingface_hub


def model_card(model, env_id: str, repo_id: str, model_name: str, results: dict) -> str:
    """The README.md of a packaged model: Hub metadata, what it is (sb3-mwm, the preset, the paper), its
    evaluation and how to load it."""
    algo = type(model).__name__
    config = model.config
    parameters = sum(p.numel() for p in model.policy.parameters())
    success = results.get("success_rate")
    metadata = {
        "library_name": "stable-baselines3",
        "tags": [env_id, "deep-reinforcement-learning", "reinforcement-learning", "stable-baselines3", "sb3-mwm"],
        "model-index": [
            {
                "name": algo,
                "results": [
                    {
                        "task": {"type": "reinforcement-learning", "name": "reinforcement-learning"},
                        "dataset": {"name": env_id, "type": env_id},
                        "metrics": [
                            {
                                "type": "mean_reward",
                                "value": f"{results['mean_reward']:.2f} +/- {results['std_reward']:.2f}",
                                "name": "mean_reward",
                            }
                        ],
                    }
                ],
            }
        ],
    }
    import yaml

    lines = [
        "---",
        yaml.safe_dump(metadata, sort_keys=False).strip(),
        "---",
        "",
        f"# {algo} (sb3-mwm) on {env_id}",
        "",
        f"A **{algo}** agent trained with sb3-mwm (`pip install sb3-mwm`): Masked World Models ({PAPER}, "
        f"{PAPER_URL}) and its DreamerV2 baseline in PyTorch, as Stable-Baselines3 algorithms.",
        "",
        f"- Preset: `{config.preset}`; {parameters / 1e6:.2f} M parameters; precision `{model.policy.amp}`.",
        f"- Trained for {model.num_timesteps:,} policy steps (action repeat 2: {2 * model.num_timesteps:,} env steps).",
        f"- Evaluation: {results['n_eval_episodes']} episodes, `deterministic=True` (the posterior's and the "
        f"actor's modes): mean return {results['mean_reward']:.1f} ± {results['std_reward']:.1f}"
        + (f", success rate {success:.2f}." if success is not None else "."),
        "- The model zip holds every network and optimiser, not the replay buffer.",
        "",
        "## Usage",
        "",
        "```python",
        "import gymnasium as gym",
        f"from sb3_mwm import {algo}",
        "from huggingface_sb3 import load_from_hub",
        "",
        f'path = load_from_hub("{repo_id}", "{model_name}.zip")  # needs TRUST_REMOTE_CODE=True (a pickle)',
        f'model = {algo}.load(path, env=gym.make("{env_id}"))',
        "```",
        "",
        f"Files: `{model_name}.zip` (the model), `config.json` (its saved data), `results.json` (the evaluation),",
        "`replay.mp4` (one deterministic episode).",
        "",
    ]
    return "\n".join(lines)


def package(
    model,
    env_id: str,
    repo_id: str,
    local_dir: str | pathlib.Path = "hub",
    model_name: str | None = None,
    eval_env=None,
    n_eval_episodes: int = 10,
    video_episodes: int = 1,
    seed: int = 0,
) -> pathlib.Path:
    """Write the Hub package of ``model`` to ``local_dir/<repo name>``: the model zip (no replay), its
    ``config.json``, an evaluation (``results.json``), a replay video and the model card. Returns the folder."""
    from sb3_mwm.common.visuals import rollout, write_video

    if "/" not in repo_id:
        raise ValueError(f"repo_id must be 'user_or_org/name', got {repo_id!r}")
    model_name = model_name or f"{type(model).__name__.lower()}-{env_id}"
    folder = pathlib.Path(local_dir) / repo_id.split("/")[1]
    folder.mkdir(parents=True, exist_ok=True)
    model.save(folder / model_name)
    with zipfile.ZipFile(folder / f"{model_name}.zip") as archive:
        data = json.loads(archive.read("data"))
    import stable_baselines3

    data["system_info"] = stable_baselines3.get_system_info(print_info=False)[0]
    (folder / "config.json").write_text(json.dumps(data))
    env = eval_env if eval_env is not None else _make_env(env_id)
    episodes = rollout(model, env, episodes=n_eval_episodes, deterministic=True, seed=seed)
    returns = [e["return"] for e in episodes]
    results = {
        "mean_reward": float(np.mean(returns)),
        "std_reward": float(np.std(returns)),
        "success_rate": float(np.mean([e["success"] for e in episodes])),
        "is_deterministic": True,
        "n_eval_episodes": n_eval_episodes,
        "eval_protocol": "mode",
        "episode_seeds": [seed + k for k in range(n_eval_episodes)],
        "eval_datetime": datetime.datetime.now().isoformat(),
    }
    (folder / "results.json").write_text(json.dumps(results, indent=1))
    if video_episodes:
        if getattr(env, "render_mode", None) != "rgb_array":
            raise ValueError(f"the video needs an env with render_mode='rgb_array', got {env.render_mode!r}")
        replay = rollout(model, env, episodes=video_episodes, deterministic=True, seed=seed, render=True)
        write_video(folder / "replay.mp4", np.concatenate([e["frames"] for e in replay]), fps=20)
    (folder / "README.md").write_text(model_card(model, env_id, repo_id, model_name, results))
    if eval_env is None:
        env.close()
    return folder


def _make_env(env_id: str):
    import gymnasium as gym

    import sb3_mwm  # noqa: F401  (registers our ids)

    return gym.make(env_id, render_mode="rgb_array")


def upload(folder: str | pathlib.Path, repo_id: str, token: str | None = None, commit_message: str | None = None):
    """Upload a packaged folder to the Hub repo ``repo_id`` (created if needed); returns its URL."""
    hub = _hub()
    folder = pathlib.Path(folder)
    try:
        api = hub.HfApi(token=token)
        url = api.create_repo(repo_id=repo_id, exist_ok=True)
        api.upload_folder(repo_id=repo_id, folder_path=folder, commit_message=commit_message or "Upload sb3-mwm agent")
    except Exception as error:  # network, auth, offline mode: all leave the package where it is
        raise HubUploadError(
            f"Uploading to the Hub repo {repo_id!r} failed ({type(error).__name__}: {error}). The package is "
            f"complete in {folder}: upload it later with `hf upload {repo_id} {folder}` (after `hf auth login`)."
        ) from error
    return url


def package_to_hub(model, env_id: str, repo_id: str, local_dir="hub", token=None, commit_message=None, **kwargs):
    """:func:`package` then :func:`upload`: like huggingface_sb3's ``package_to_hub``, but everything is on
    disk before the upload, which fails with a :class:`HubUploadError` naming the folder."""
    folder = package(model, env_id, repo_id, local_dir, **kwargs)
    return upload(folder, repo_id, token, commit_message)


def load_from_hub(repo_id: str, filename: str) -> str:
    """Download ``filename`` of the Hub repo ``repo_id`` (huggingface_sb3's ``load_from_hub``); returns its
    local path, for ``MWM.load`` / ``DreamerV2.load``."""
    try:
        from huggingface_sb3 import load_from_hub as download
    except ImportError as error:
        raise ImportError("loading from the Hub needs huggingface_sb3: pip install 'sb3-mwm[zoo]'") from error
    return download(repo_id, filename)
