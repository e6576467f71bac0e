"""The synthetic tabletop world of ``ljepa synth`` as a gymnasium environment, ``ljepa/Tabletop-v0``.

An episode is what ``ljepa plan closed-loop --protocol P --seeds S`` calls its episode ``e``:
``env.reset(seed=S, options={"episode": e})`` draws task ``e mod tasks``. With
``protocol="expert-final"`` (the default here) that is its initial scene and the goal that the
scripted expert reaches in ``demo_steps`` steps (budget 80). With ``protocol="dataset"``, the
public protocol and the CLI's default, it is a held-out demo of ``demo_min_steps`` to
``demo_max_steps`` steps, a start in it at least ``goal_offset`` steps before its end, and the goal
the demo's state and frame ``goal_offset`` steps on (budget 50); a start already within the
tolerance is drawn again, as the CLI draws it. ``info`` then holds ``start_step``,
``demo_steps``, ``redraws`` and ``expert_actions`` (the demo's own actions, the expert-replay
row), and replaying a ``closed_loop.json`` row's ``actions`` reproduces that row's episode.
Success is the task's object within ``tolerance`` metres of its goal position, checked after
every step as the CLI checks it. That step gives reward 1 and ``terminated``. ``truncated``
comes at ``budget`` steps.

Observations are a dict. ``rgb`` and ``goal_rgb`` are ``uint8 [S,S,3]`` in LIBERO's stored row
order (upside down, as LIBERO's environments give them, so ``Encoder``'s default
``flip="vertical"`` turns them upright). ``proprio`` is ``float64 [8]``: end-effector position,
orientation as an axis-angle, and the two finger joints. ``goal_proprio`` has the same layout.
Actions are raw ``[7]`` values in [-1, 1]: Δx, Δy, Δz, rotation (3) and the gripper (±1).
``render()`` returns the upright frame.

Needs gymnasium (``pip install ljepa[gym]``); importing this module registers the id.
"""

import numpy as np

try:
    import gymnasium as gym
    from gymnasium import spaces
except ImportError as e:  # pragma: no cover - the optional dependency
    raise ImportError("ljepa.env needs gymnasium: pip install gymnasium") from e

from ._native import SynthEpisode

ENV_ID = "ljepa/Tabletop-v0"


class TabletopEnv(gym.Env):
    """The ``synth`` world, one pushing task per episode (see the module's note)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, render_mode=None, tasks=5, demo_steps=80, budget=None, tolerance=0.03,
                 image_size=128, protocol="expert-final", goal_offset=25, demo_min_steps=64,
                 demo_max_steps=88):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r}: only 'rgb_array' is supported")
        if protocol not in ("expert-final", "dataset"):
            raise ValueError(f"protocol {protocol!r}: 'expert-final' or 'dataset'")
        self.render_mode = render_mode
        self.tasks, self.demo_steps, self.image_size = tasks, demo_steps, image_size
        self.protocol, self.goal_offset = protocol, goal_offset
        self.demo_min_steps, self.demo_max_steps = demo_min_steps, demo_max_steps
        # the CLI's --eval-budget default of each protocol
        if budget is None:
            budget = 50 if protocol == "dataset" else 80
        self.budget, self.tolerance = budget, tolerance
        s = image_size
        image = spaces.Box(0, 255, (s, s, 3), np.uint8)
        state = spaces.Box(-np.inf, np.inf, (8,), np.float64)
        self.observation_space = spaces.Dict(
            {"rgb": image, "proprio": state, "goal_rgb": image, "goal_proprio": state}
        )
        # the world clamps every component to [-1, 1] (data::synth::Scene::step)
        self.action_space = spaces.Box(-1.0, 1.0, (7,), np.float32)
        self._world = None

    def _obs(self):
        w = self._world
        return {
            "rgb": w.render(stored=True),
            "proprio": np.asarray(w.proprio(), np.float64),
            "goal_rgb": w.goal_image(stored=True),
            "goal_proprio": np.asarray(w.goal_proprio, np.float64),
        }

    def _info(self):
        w = self._world
        info = {"task": w.task, "episode": self._episode, "seed": self._seed,
                "distance": w.distance(), "steps": w.steps}
        if w.start_step is not None:
            info.update(start_step=w.start_step, demo_steps=w.demo_steps, redraws=w.redraws,
                        expert_actions=np.asarray(w.expert_actions, np.float64))
        return info

    def reset(self, *, seed=None, options=None):
        """options: ``episode`` (default 0), and ``tasks``, ``demo_steps``, ``budget``,
        ``tolerance`` (and with the dataset protocol ``goal_offset``) to override the
        constructor's for this episode."""
        super().reset(seed=seed)
        o = dict(options or {})
        # without a seed, one drawn from the environment's generator (gymnasium's convention)
        self._seed = int(seed) if seed is not None else int(self.np_random.integers(2**63))
        self._episode = int(o.pop("episode", 0))
        self._budget = int(o.pop("budget", self.budget))
        self._tolerance = float(o.pop("tolerance", self.tolerance))
        tasks = int(o.pop("tasks", self.tasks))
        demo_steps = int(o.pop("demo_steps", self.demo_steps))
        goal_offset = int(o.pop("goal_offset", self.goal_offset))
        if o:
            raise ValueError(f"unknown reset options: {sorted(o)}")
        if self.protocol == "dataset":
            self._world = SynthEpisode.dataset(
                self._seed, self._episode, tasks, goal_offset, self.demo_min_steps,
                self.demo_max_steps, self._tolerance, self.image_size, self._budget)
        else:
            self._world = SynthEpisode(self._seed, self._episode, tasks, demo_steps,
                                       self.image_size)
        return self._obs(), self._info()

    def step(self, action):
        if self._world is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        self._world.step(a.tolist())
        success = self._world.distance() < self._tolerance
        truncated = self._world.steps >= self._budget and not success
        return self._obs(), float(success), bool(success), bool(truncated), self._info()

    def render(self):
        if self._world is None:
            return None
        return self._world.render()


gym.register(id=ENV_ID, entry_point="ljepa.env:TabletopEnv", max_episode_steps=None)

__all__ = ["ENV_ID", "TabletopEnv"]
