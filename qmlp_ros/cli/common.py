"""Small helpers shared by the subcommands: env dims, errors, JSON output."""

from __future__ import annotations

import json
import sys

from .errors import CLIError


def env_dims(env_id: str) -> tuple[int, int, list[float], list[float]]:
    """(obs_dim, act_dim, action_low, action_high) of a Gymnasium env with a Box action space."""
    from sim_bridge.envs import EnvError, env_info

    try:
        info = env_info(env_id)
    except EnvError as e:
        raise CLIError(str(e)) from None
    return info.obs_dim, info.act_dim, info.action_low, info.action_high


def print_json(obj) -> None:
    json.dump(obj, sys.stdout, indent=2, sort_keys=False)
    sys.stdout.write("\n")
