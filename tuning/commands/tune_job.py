"""The :class:`tuning.run.TuneJob` that ``nsi-jax tune``'s options describe: robot, spec,
objective, parameterization, settings, start gains (converted to the family's law with
``--for``), family options. Each error names the option."""

from __future__ import annotations

import argparse
import sys

from nsi_jax.cli import options


def family_options_arg(args) -> dict:
    """The mapping of ``--family-options`` (YAML text), {} when absent; needs --family."""
    import yaml

    from nsi_jax.errors import ConfigError
    from nsi_jax.runtime.config import safe_load

    text = getattr(args, "family_options", None)
    if text is None:
        return {}
    if getattr(args, "family", None) is None:
        raise ConfigError("--family-options: needs --for (the options are a controller's)")
    try:
        data = safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"--family-options: not YAML ({str(e).splitlines()[0]})") from e
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(
            f"--family-options: expected a mapping like '{{key: value}}', got {text!r}"
        )
    return data


def job_from_args(args: argparse.Namespace):
    """The :class:`tuning.run.TuneJob` of the command line and its start θ (errors name the
    option)."""
    from nsi_jax.errors import ConfigError

    from .. import objective as obj
    from ..params import Parameterization
    from ..run import TuneJob
    from ..tuner import TuneSettings

    robot = options.load_robot(args.robot)
    spec = options.load_spec_arg(args, robot, obj.DEFAULT_SPEC)
    objective = obj.ObjectiveSpec()
    if args.objective is not None:
        try:
            objective = obj.ObjectiveSpec.from_yaml(args.objective)
        except ConfigError as e:
            raise ConfigError(f"--objective: {e}") from e
    frozen = tuple(g.strip() for g in args.freeze.split(",") if g.strip())
    family = getattr(args, "family", None)
    try:
        param = Parameterization.for_robot(robot, kind=args.param, freeze=frozen, family=family)
    except ConfigError as e:
        raise ConfigError(f"--param/--freeze: {e}") from e
    family_options = _resolved_family_options(args, family)
    start = _start_gains(args, robot, family)
    try:
        theta0 = param.init_theta(start)
    except ConfigError as e:
        raise ConfigError(f"--gains: {e}") from e
    settings = TuneSettings(
        steps=args.steps,
        batch=args.batch,
        heldout=args.heldout,
        eval_every=args.eval_every,
        learning_rate=args.lr,
        seed=args.seed,
        mode=args.mode,
    )
    job = TuneJob(robot, spec, objective, param, settings, start, args.risk, family, family_options)
    return job, theta0


def _resolved_family_options(args: argparse.Namespace, family: str | None):
    """``--family-options`` resolved against the family's defaults (None without --for)."""
    if family is None:
        return None
    from nsi_jax.errors import ConfigError
    from nsi_jax.files import families

    try:
        return families.resolve_options(family, family_options_arg(args))
    except ConfigError as e:
        raise ConfigError(f"--family-options: {e}") from e


def _start_gains(args: argparse.Namespace, robot, family: str | None):
    """The gains the tune starts from: ``--gains`` (converted to the family's law with --for),
    else the defaults (the family's own with --for)."""
    if family is None:
        return options.load_gains_arg(args, robot)
    from nsi_jax.files import families

    if args.gains is None:
        start = families.family_default_gains(family, robot)[0]
    else:
        start = _family_start(args.gains, robot, family)
    for issue in families.family_gains_check(family, start):
        print(f"nsi-jax: warning: --gains: {issue}; projected onto {family}", file=sys.stderr)
    return start


def _family_start(path: str, robot, family: str):
    """Start gains for ``tune --for family --gains path``: gains of another law (e.g. a
    canonical tune) are converted as ``export`` converts them, and the tune refits the
    controller's parameters from that projection."""
    from nsi_jax import robot_formats
    from nsi_jax.errors import ConfigError
    from nsi_jax.files.gains_io import canonical_family, gains_from_dict, read_yaml

    try:
        data = read_yaml(path)
        gains = gains_from_dict(data, robot, source=path)
    except ConfigError as e:
        raise ConfigError(f"--gains: {e}") from e
    meta = data.get("meta") if isinstance(data.get("meta"), dict) else {}
    src_family, src_options = canonical_family(meta)
    if src_family == family:
        return gains
    rsg, changes, _ = robot_formats.convert(
        gains, robot, family, source_family=src_family, source_options=src_options
    )
    print(
        f"nsi-jax: --gains: converted to {family} as `export` would ({len(changes)} change(s)); "
        "tuning from that projection",
        file=sys.stderr,
    )
    return rsg.gains
