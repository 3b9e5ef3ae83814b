"""The paper's ablations and variants on a few tasks, through the same machinery as metaworld50.py.

    python benchmarks/ablations.py --variants mwm mwm-cls mwm-pixel-mask --tasks drawer-open push --device cuda
    python benchmarks/ablations.py --variants mwm mwm-frozen-transfer --autoencoder-from push_model.zip \\
        --tasks pick-place push-back drawer-open

Variants (paper figure): mwm (the default), mwm-pixel-mask (MAE pixel-patch masking, Fig. 8),
mwm-plain-ae (mask ratio 0), mwm-mask-0.5, mwm-cls (CLS-only world-model input, Fig. 11a),
mwm-ae-small / mwm-ae-large (AE depth, Fig. 11b), mwm-no-ae-reward (Fig. 16), mwm-frozen-transfer and
mwm-transfer (AE from another task's model, frozen or trained on, Fig. 15), dreamerv2, dreamerv2-vit
(Fig. 11c). Writes per-run results, summary.csv / summary.md and one curves.png with every variant.

Three variants test what a shrunk preset (``small``) changes on MWM's side only: mwm-feature-256 weights
the world model's feature loss as if it summed over the paper's 256 AE channels (x2 at ``small``'s 128;
the default at paper size), mwm-ae-batch-x4 trains the AE on 4x the preset's frames per update, and
mwm-ae-init-paper gives the AE the paper's 5 000 AE-only updates after the prefill, with its 2 500-update
warm-up (``small``: 1 000 and 500; the default at paper size): the fair comparison's training logs found
the ``small`` MWM's posterior nearly empty and its policy behind DreamerV2's in its first 5K policy steps
of training. mwm-reward-x10 weights the world model's reward loss 10x: the fair comparison's reward probe
found the ``small`` MWM's reward model under-predicting the rare large rewards, and this weight lifting
its fit (benchmarks/results/fair_cpu/README.md). Two variants depart from the paper, as remedies the
representation probe tests (benchmarks/representation_probe.py): mwm-free-nats-1 (DreamerV3's free nats:
no KL gradient below 1 nat a step) and mwm-paper-ratios (the paper's AE frames per world-model frame,
the feature weight of 256 channels and a longer AE-only start, at the preset's sizes). mwm-ae-<width>x<depth>
(width 128, 192, 256 x depth 2, 4) is the probe's AE-size axis: the AE alone resized, the world model as the
preset's. dreamerv2-cnn-36 and dreamerv2-cnn-48 widen DreamerV2's CNN encoder and decoder as the 192- and 256-wide AEs
widen MWM's (the paper's 48 at 256), so each AE size has its like-for-like baseline. mwm-ae-frames draws the
AE's frames one by one, uniformly (the paper's text), instead of as the consecutive steps of world-model
windows (the authors' code).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

from sb3_mwm.benchmarking import (
    add_metaworld_arguments,
    add_run_arguments,
    command_line,
    metaworld_run_fields,
    metaworld_specs,
    run_and_summarize,
)
from sb3_mwm.common.config import MWMConfig, get_config


def paper_ratios(config: MWMConfig) -> dict:
    """The paper's ratios at ``config``'s sizes: AE frames per world-model frame (1 024 / 2 500), the feature
    loss weighted as if summed over 256 channels, and at least 4 000 AE-only updates with a 2 000-update
    warm-up (at ``small`` size 10x the AE frames before the world model starts). At the paper's sizes it
    changes nothing."""
    world_model_frames = config.batch_size * config.batch_length
    ae_batch = -(-round(1024 / 2500 * world_model_frames) // 32) * 32  # rounded up to a multiple of 32
    return {
        "ae_batch_size": max(ae_batch, config.ae_batch_size),
        "reconstruction_scale": 256 / config.ae_width,
        "ae_init_updates": max(4000, config.ae_init_updates),
        "ae_warmup": max(2000, config.ae_warmup),
    }


def ae_size(width: int, depth: int) -> dict:
    """An AE of ``width`` channels and ``depth`` encoder blocks, its decoder as wide and 2 (``depth`` 2) or 3
    (``depth`` 4) blocks deep, its stem at width/8, /4, /2: ``ae-128x2`` is ``small``'s AE, ``ae-256x4``
    the paper's."""
    return {
        "stem_channels": (width // 8, width // 4, width // 2),
        "ae_width": width,
        "ae_depth": depth,
        "ae_decoder_width": width,
        "ae_decoder_depth": 2 if depth <= 2 else 3,
    }


AE_SIZES = [(width, depth) for width in (128, 192, 256) for depth in (2, 4)]
"""The probe's AE-size axis (variants ``mwm-ae-<width>x<depth>``)."""


def cnn_width_for(ae_width: int) -> int:
    """DreamerV2's CNN depth widened as MWM's AE is: ``cnn_depth`` 48 at the paper's AE width 256, so 24 at
    ``small``'s 128 and 36 at 192 (variants ``dreamerv2-cnn-<depth>``, the like-for-like baseline of an
    ``mwm-ae-<width>x<depth>`` row)."""
    return 48 * ae_width // 256


# A variant's overrides: fixed, or a function of the config it changes (the preset with --config applied).
VARIANTS: dict[str, tuple[str, dict | Callable[[MWMConfig], dict]]] = {
    "mwm": ("mwm", {}),
    "mwm-pixel-mask": ("mwm", {"mask_type": "pixel"}),
    "mwm-plain-ae": ("mwm", {"mask_ratio": 0.0}),
    "mwm-mask-0.5": ("mwm", {"mask_ratio": 0.5}),
    "mwm-cls": ("mwm", {"wm_input": "cls"}),
    "mwm-ae-small": ("mwm", {"ae_depth": 2, "ae_decoder_depth": 2}),
    "mwm-ae-large": ("mwm", {"ae_depth": 8, "ae_decoder_depth": 4}),
    "mwm-no-ae-reward": ("mwm", {"ae_reward_head": False}),
    "mwm-feature-256": ("mwm", lambda config: {"reconstruction_scale": 256 / config.ae_width}),
    "mwm-ae-batch-x4": ("mwm", lambda config: {"ae_batch_size": 4 * config.ae_batch_size}),
    "mwm-reward-x10": ("mwm", {"reward_scale": 10.0}),
    "mwm-reward-gaussian": ("mwm", {"reward_dist": "gaussian"}),  # DreamerV2's head: ½ squared error on raw rewards
    "mwm-ae-init-paper": ("mwm", {"ae_init_updates": 5000, "ae_warmup": 2500}),
    # Departures from the paper, remedies the probe tests (benchmarks/representation_probe.py).
    "mwm-free-nats-1": ("mwm", {"free_bits": 1.0}),  # DreamerV3's free nats: no KL gradient below 1 nat a step
    "mwm-paper-ratios": ("mwm", paper_ratios),
    **{f"mwm-ae-{width}x{depth}": ("mwm", ae_size(width, depth)) for width, depth in AE_SIZES},
    "mwm-ae-frames": ("mwm", {"ae_batch_from": "frames"}),  # the paper's text: AE frames drawn one by one
    "mwm-frozen-transfer": ("mwm", {"freeze_autoencoder": True}),
    "mwm-transfer": ("mwm", {}),
    "dreamerv2": ("dreamerv2", {}),
    "dreamerv2-vit": ("dreamerv2", {"dreamer_encoder": "vit"}),
    **{f"dreamerv2-cnn-{depth}": ("dreamerv2", {"cnn_depth": depth}) for depth in map(cnn_width_for, (192, 256))},
}
TRANSFER = {"mwm-frozen-transfer", "mwm-transfer"}


def variant_overrides(variant: str, preset: str, overrides: dict) -> dict:
    """The config overrides of ``variant`` on ``preset``; ``overrides`` (--config) win over the variant's.

    Every variant's result is resolved here, so an unknown or invalid option stops the script before any run
    starts (not in a worker)."""
    changes = VARIANTS[variant][1]
    if callable(changes):
        changes = changes(get_config(preset, **overrides))
    merged = {**changes, **overrides}
    get_config(preset, **merged)
    return merged


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", nargs="+", default=["mwm", "mwm-cls", "mwm-pixel-mask"], choices=list(VARIANTS))
    parser.add_argument("--tasks", nargs="+", default=["drawer-open", "push", "pick-place"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    add_run_arguments(parser, preset="metaworld", out="benchmarks/out/ablations")
    add_metaworld_arguments(parser)
    parser.add_argument("--autoencoder-from", default=None, help="saved MWM model for the transfer variants")
    args = parser.parse_args(argv)
    if TRANSFER & set(args.variants) and not args.autoencoder_from:
        parser.error("the transfer variants need --autoencoder-from MODEL.zip")
    command = command_line("benchmarks/ablations.py", argv)
    specs = []
    for variant in args.variants:
        algo = VARIANTS[variant][0]
        fields = metaworld_run_fields(args)
        try:  # an unknown or invalid --config option, or an unknown task
            fields["overrides"] = variant_overrides(variant, args.preset, fields["overrides"])
            if variant in TRANSFER:
                fields["overrides"]["autoencoder_from"] = args.autoencoder_from
            specs += metaworld_specs(
                args.tasks, args.seeds, args.budget_scale, algo=algo, label=variant, command=command, **fields
            )
        except (TypeError, ValueError) as error:
            raise SystemExit(str(error)) from error
    print(f"{len(specs)} runs: variants {args.variants} x tasks {args.tasks} x seeds {args.seeds}")
    print(run_and_summarize(specs, args))


if __name__ == "__main__":
    main()
