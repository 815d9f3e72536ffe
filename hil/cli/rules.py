"""``hil teach`` and ``hil rules``: the gripper teacher's rule base, and a rule base as seed 001's Table 1."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from hil.cli.common import EXIT_ERROR, EXIT_OK
from hil.common.errors import ConfigError


def cmd_teach(args: argparse.Namespace) -> int:
    """Record the teacher's labelled dataset and train the supervised rules on it."""
    import numpy as np

    from hil.config import load_config
    from hil.experiments.gripper_sensor_failure import supervised_rules
    from learners.fuzzy import rule_table

    config = load_config(args.config)
    if config.rig.kind != "gripper":
        raise ConfigError(args.config, "rig.kind", "hil teach needs a gripper rig")
    out = supervised_rules(
        config, args.seed, max_epochs=args.max_epochs, trials=args.trials, teacher=args.teacher
    )
    args.out.mkdir(parents=True, exist_ok=True)
    out["dataset"].save(args.out / "dataset.npz")
    np.savez(args.out / "rules.npz", w=out["net"].w)
    train = out["train"]
    print(
        f"hil: {len(out['dataset'].targets)} samples from {out['dataset'].trials_kept} good trials "
        f"(of {out['dataset'].trials_run}); back-propagation {train.epochs} epochs, criterion "
        f"{train.mse_history[-1]:.4f} ({'met' if train.converged else 'not met'}); "
        f"wrote {args.out / 'dataset.npz'} and {args.out / 'rules.npz'}",
        file=sys.stderr,
    )
    for line in rule_table(out["net"]):
        print(line)
    return EXIT_OK


def cmd_rules(args: argparse.Namespace) -> int:
    """Print the learned rule base of a GARIC or hybrid checkpoint (seed 001 Table 1)."""
    from hil.core.checkpoint import CheckpointStore, read_checkpoint
    from learners.fuzzy import NeurofuzzyNetwork

    path: Path = args.checkpoint
    how = (
        "a gripper run with a GARIC or hybrid learner writes checkpoints under its [checkpoint] "
        "directory (hil run deploy/gripper-sim.toml), and hil teach CONFIG --out DIR writes DIR/rules.npz"
    )
    if not path.exists():
        print(f"hil: {path}: no such checkpoint: {how}", file=sys.stderr)
        return EXIT_ERROR
    if path.suffix == ".npz":
        return _print_rules(_teach_rules(path, args.config), path, "hil teach", args.threshold)
    if path.is_dir():
        found = CheckpointStore(path).load_latest()
        if found is None:
            print(f"hil: {path}: no usable checkpoint: {how}", file=sys.stderr)
            return EXIT_ERROR
        payload, info = found
        path = info.path
    else:
        payload = read_checkpoint(path)
    learner = payload.get("learner", {})
    hyper = learner.get("hyper", {})
    arrays = learner.get("arrays", {})
    if "w" in arrays and "slip_centres" not in hyper:
        print(
            f"hil: {path}: {learner.get('kind')} on a fuzzy grid; Table 1 is for the gripper's slip x force",
            file=sys.stderr,
        )
        return EXIT_ERROR
    if "w" not in arrays:
        print(
            f"hil: {path}: learner {learner.get('kind')!r} has no rule base (not GARIC or hybrid)",
            file=sys.stderr,
        )
        return EXIT_ERROR
    net = NeurofuzzyNetwork(
        hyper["slip_centres"], hyper["force_centres"], hyper["output_centres"],
        output_width=float(hyper["output_width"]), weights=arrays["w"],
        fast=False,  # only printed, never evaluated: nothing to compile
    )  # fmt: skip
    return _print_rules(net, path, str(learner.get("kind")), args.threshold)


def _teach_rules(path: Path, config: Path | None) -> Any:
    """The rule base in a ``hil teach`` rules.npz, on the term centres of ``config`` (or GARIC's
    defaults, which ``hil teach`` uses unless the config changes them).

    Raises:
        ConfigError: the file holds no ``w`` of the grid's shape, or the config cannot be read.
    """
    import numpy as np

    from hil.config import GARICConfig, load_config
    from learners.fuzzy import NeurofuzzyNetwork

    learner = load_config(config).learner if config is not None else GARICConfig()
    f = learner.fuzzy if isinstance(learner, GARICConfig) else GARICConfig().fuzzy
    try:
        with np.load(path, allow_pickle=False) as data:
            w = np.asarray(data["w"], dtype=float)
        return NeurofuzzyNetwork(
            f.slip_centres_mm_s,
            f.force_centres_mN,
            f.output_centres_V,
            output_width=f.output_width_V,
            weights=w,
            fast=False,  # only printed, never evaluated: nothing to compile
        )
    except (OSError, KeyError, ValueError) as exc:
        raise ConfigError(
            str(path), "w", f"not a rule base of hil teach for these term centres: {exc}"
        ) from exc


def _print_rules(net: Any, path: Path, kind: str, threshold: float) -> int:
    """Print Table 1's grid and rule list; a reader that goes away (``| head``) ends it quietly."""
    from learners.fuzzy import rule_grid, rule_table

    try:
        print(f"# {path} ({kind}): rule confidences >= {threshold}")
        print(rule_grid(net, threshold))
        print()
        for line in rule_table(net, threshold):
            print(line)
        sys.stdout.flush()
    except BrokenPipeError:
        # The reader closed the pipe: point stdout at nothing so the exit flush cannot fail again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    return EXIT_OK
