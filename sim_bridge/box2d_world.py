"""A new Box2D world at every reset of BipedalWalker, so an episode depends on nothing before it.

Gymnasium's BipedalWalker makes one `Box2D.b2World` in `__init__` and keeps it for the env's
life: `reset` destroys the terrain, hull and legs and builds new ones in the same world. The
world's broad-phase tree and contact lists keep the shape of every earlier episode, and the
solver visits contacts in an order that follows it, so the same reset RNG state and the same
actions give other floating-point results after other histories (measured with gymnasium 1.4.0:
after one earlier episode, returns 200 steps later apart by 1.2 points; after 30, by 5e-5).
Training's checkpoints rebuild the episode in progress by resetting a new env to the saved RNG
state and replaying the actions (training/trainer.py), which needs the episode to be a function
of those alone. `FreshBox2DWorld` gives BipedalWalker a new, empty world before each reset, as
its first reset has: the episodes are drawn exactly as before (the same terrain and start for
the same RNG state), only the history's floating-point trace is gone. `make_env` wraps every
BipedalWalker in it, for training, evaluation and the bridge alike.

It calls the env's private `_destroy` (gymnasium 1.x): tests/test_box2d_world.py pins it, so a
gymnasium upgrade that changes it fails loudly.
"""

from __future__ import annotations

import gymnasium as gym


def needs_fresh_world(env: gym.Env) -> bool:
    """Whether `env` is a BipedalWalker (normal or hardcore), the one kept-world Box2D env we train."""
    return type(env.unwrapped).__name__ == "BipedalWalker" and hasattr(env.unwrapped, "world")


class FreshBox2DWorld(gym.Wrapper):
    """Resets a BipedalWalker in a new `Box2D.b2World` (as its `__init__` makes it) every time."""

    def reset(self, **kwargs):
        import Box2D  # type: ignore[import-untyped]  # Box2D ships no type information

        u = self.env.unwrapped
        u._destroy()  # the bodies of the old world, so reset's own _destroy finds none to remove
        u.world = Box2D.b2World()
        return self.env.reset(**kwargs)
