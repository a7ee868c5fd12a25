"""The policies shipped with the project, under policies/shipped/.

Each shipped policy is `<Env>-<algo>-<actor>.safetensors`, with its run's progress.csv and
the command that made it beside it (`<name>.progress.csv`, `<name>.command`).
"""

from __future__ import annotations

from pathlib import Path

SHIPPED_DIR = Path(__file__).resolve().parent / "shipped"
DEFAULT_BY_ENV = {
    "HalfCheetah-v5": "HalfCheetah-v5-td3-qmlp",
    "Hopper-v5": "Hopper-v5-sac-qmlp",
}
DEFAULT_ENV = "HalfCheetah-v5"


def shipped_policies() -> list[Path]:
    return sorted(SHIPPED_DIR.glob("*.safetensors"))


def default_policy(env_id: str = DEFAULT_ENV) -> Path:
    """The shipped policy `qmlp sim` uses for `env_id`; FileNotFoundError says what exists."""
    name = DEFAULT_BY_ENV.get(env_id)
    candidates = [SHIPPED_DIR / f"{name}.safetensors"] if name else []
    candidates += sorted(SHIPPED_DIR.glob(f"{env_id}-*.safetensors"))
    for c in candidates:
        if c.is_file():
            return c
    have = ", ".join(p.stem for p in shipped_policies()) or "none"
    raise FileNotFoundError(
        f"no shipped policy for {env_id} (shipped: {have}); pass --policy FILE, e.g. one made by `qmlp train`"
    )
