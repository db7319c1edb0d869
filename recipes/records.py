"""What a training run records beside its metrics: the variant the report groups it by, the user, the
demo set's content digest."""

from __future__ import annotations

from pathlib import Path

from recipes.config import RESUMABLE_CHANGES, Config, flag, flatten
from recipes.presets import presets

# Options that say where, how long or how visibly a run goes, not what it learns: they do not make a
# variant (seeds are the repeats of one variant).
NOT_THE_METHOD = (*RESUMABLE_CHANGES, "train.seed", "train.threads", "train.precision", "log.tracking_uri",
                  "log.experiment", "log.run_name", "log.method", "log.group", "log.out_dir", "log.preset",
                  "eval.num_envs", "env.parallel", "demo.collect_missing")


def variant(cfg: Config) -> str:
    """What a run ran, as the report groups it: its preset (or its method tag without one) and each
    option, outside :data:`NOT_THE_METHOD`, that differs from that preset, as a flag, e.g.
    ``push-ours --agent.critics 2``. Runs of one variant differ by seed only."""
    table = presets()
    base = table[cfg.log.preset][1] if cfg.log.preset in table else None
    name = cfg.log.preset if base is not None else cfg.log.method
    if base is None:
        return name
    ref, given = flatten(base), flatten(cfg)
    changed = [f"{flag(k)} {_flag_value(given[k])}" for k in sorted(given)
               if k not in NOT_THE_METHOD and given[k] != ref.get(k)]
    return " ".join([name, *changed])


def _flag_value(value) -> str:
    return " ".join(map(str, value)) if isinstance(value, tuple) else str(value)


def _user() -> str:
    import getpass

    try:
        return getpass.getuser()
    except (KeyError, OSError):  # no user name in this container
        return "unknown"


def demo_set_digest(path: str | Path) -> str:
    """sha256 over a demo set's files (names and contents, in sorted order): two sets at one path with
    other contents get other digests."""
    import hashlib

    digest = hashlib.sha256()
    root = Path(path)
    for file in sorted(p for p in root.rglob("*") if p.is_file()):
        digest.update(str(file.relative_to(root)).encode())
        with file.open("rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                digest.update(chunk)
    return digest.hexdigest()
