"""Type stubs of ``ljepa._native`` (the compiled half of the package).

Shapes: B batch, T frames, H×W image, N object slots, S tokens per frame (slots + action +
proprio), D slot width, A stacked action width (action_dim × action_block), P proprio width,
K candidates, P' patches. Actions and proprio given to the models are *normalised* with the
training split's statistics (``SlotFolder.action_stats``), as ``ljepa extract`` records them.
"""

from os import PathLike
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

_Path = Union[str, PathLike]
_F32 = npt.NDArray[np.float32]
_U8 = npt.NDArray[np.uint8]
_Stats = Union["SlotFolder", Tuple[Sequence[float], Sequence[float]]]

class Encoder:
    """A VideoSAUR slot encoder (DINOv2 backbone, slot attention, transition predictor)."""

    @staticmethod
    def load(path: _Path, dtype: str = "f32", device: str = "cpu") -> "Encoder":
        """Loads an export of ``export/export_videosaur.py``. dtype "f32" or "bf16" (the
        matrix products' inputs); device "cpu" or "cuda[:N]"."""
    @property
    def config(self) -> Dict[str, Any]: ...
    @property
    def num_slots(self) -> int: ...
    @property
    def slot_dim(self) -> int: ...
    @property
    def image_size(self) -> int:
        """Side in pixels of the model's input (frames are resized to it)."""
    @property
    def dtype(self) -> str: ...
    @property
    def path(self) -> str: ...
    def encode(
        self,
        frames: _U8,
        seed: int = 0,
        flip: str = "vertical",
        masks: bool = False,
        decoder_masks: bool = False,
        frame_batch: int = 16,
    ) -> Union[_F32, Dict[str, _F32]]:
        """Encodes a clip ``uint8 [T,H,W,3]`` (or ``[B,T,H,W,3]``) RGB, as LIBERO's files
        and environments give it: one slot-attention scan from the initialisation seeded by
        ``seed`` (``ljepa encode --seed``). flip: "vertical" (LIBERO's images are stored upside
        down; the default, as ``ljepa extract``), "rotate180" (OpenVLA's convention) or "none"
        (frames already upright; what ``ljepa encode`` does with an ``rgb`` clip).
        Returns slots ``[T,N,D]`` (``[B,T,N,D]``), or a dict with ``slots``, ``masks``
        ``[T,N,P']`` (slot attention) and ``decoder_masks`` ``[T,N,P']`` when asked."""
    def start(self, seed: int = 0, flip: str = "vertical") -> "EncoderStream":
        """A streaming encoder for a control loop (see EncoderStream)."""

class EncoderStream:
    """One episode encoded frame by frame: each frame's slot attention starts from the
    previous frame's predicted slots, exactly as ``ljepa extract`` scans a demo (the first
    frame from the seeded initialisation, with the first frame's iteration count)."""

    @property
    def frames(self) -> int:
        """Frames encoded so far."""
    def step(self, frame: _U8, masks: bool = False) -> Union[_F32, Dict[str, _F32]]:
        """Encodes the next frame ``uint8 [H,W,3]``: slots ``[N,D]`` (or a dict with
        ``masks`` ``[N,P']``)."""
    def encode_goal(self, frame: _U8) -> _F32:
        """Encodes a goal frame ``uint8 [H,W,3]`` with slot attention initialised from the
        current slots (C-JEPA's ``prev_slot``, as ``ljepa plan closed-loop``): slots ``[N,D]``.
        The stream is not advanced."""

class Predictor:
    """A C-JEPA action-conditioned predictor (an export or a fine-tuned checkpoint)."""

    @staticmethod
    def load(path: _Path, dtype: str = "f32", device: str = "cpu") -> "Predictor": ...
    @property
    def config(self) -> Dict[str, Any]: ...
    @property
    def history(self) -> int:
        """History frames T_h of a window."""
    @property
    def num_preds(self) -> int:
        """Frames T_p predicted per call."""
    @property
    def num_slots(self) -> int: ...
    @property
    def slot_dim(self) -> int: ...
    @property
    def action_width(self) -> int:
        """A, the stacked action width (0 when the model takes no actions)."""
    @property
    def proprio_dim(self) -> int:
        """P (0 when the model has no proprio token)."""
    @property
    def dtype(self) -> str: ...
    @property
    def path(self) -> str: ...
    def predict(
        self,
        slots: _F32,
        actions: Optional[_F32] = None,
        proprio: Optional[_F32] = None,
    ) -> _F32:
        """One call, as ``ljepa predict``: slots ``[B,T,N,D]``, normalised actions
        ``[B,T,A]`` (with future action conditioning ``[B,T+T_p,A]``) and proprio ``[B,T,P]``;
        the batch axis may be left out. Returns the predicted token grid ``[B,T_p,S,D]``."""
    def rollout(
        self,
        history: _F32,
        actions: Optional[_F32] = None,
        proprio: Optional[_F32] = None,
        steps: int = 10,
        condition: str = "gt",
        seed: int = 0,
        action_stats: Optional[_Stats] = None,
        stride: Optional[int] = None,
        reorder: bool = True,
        zero_mode: str = "raw",
        keep_history_actions: bool = False,
        batch: int = 100,
    ) -> _F32:
        """Rolls out ``steps`` frames, as ``ljepa rollout``. history ``[B,T_h,N,D]``; actions
        normalised ``[B,rows,A]`` from the first history frame (rows ≥
        ``required_action_rows(steps)``); proprio ``[B,T_h,P]``. condition "gt", "zero",
        "random" or "shuffled", seeded as the CLI's ``--seed``; "zero" (zero_mode "raw") and
        "random" need ``action_stats``. ``batch`` is windows per call (speed only).
        Returns ``[B,steps,N,D]``."""
    def required_action_rows(
        self, steps: int, history: Optional[int] = None, stride: Optional[int] = None
    ) -> int: ...

class Planner:
    """CEM over action sequences with the public C-JEPA planning cost."""

    def __init__(
        self,
        predictor: Predictor,
        samples: int = 300,
        iterations: int = 30,
        elites: int = 30,
        horizon: int = 5,
        init_std: float = 1.0,
        seed: int = 0,
        distance: str = "mse",
        cost_frame: str = "extra",
        proprio_weight: float = 1.0,
        keep_history_actions: bool = False,
        reorder: bool = True,
        batch: int = 300,
        action_stats: Optional[_Stats] = None,
    ) -> None:
        """distance "mse" (Hungarian-matched, the public code), "cosine" or "l1-pooled"
        (V-JEPA 2-AC's); cost_frame "extra" (the public code) or "last-action". ``batch``:
        candidates per predictor call (speed only). ``action_stats`` gives ``plan_raw``."""
    def plan(
        self,
        history: _F32,
        goal: _F32,
        history_actions: Optional[_F32] = None,
        history_proprio: Optional[_F32] = None,
        goal_proprio: Optional[_F32] = None,
        init_mean: Optional[Sequence[float]] = None,
        seed: Optional[int] = None,
    ) -> Dict[str, Any]:
        """As ``ljepa plan``: history slots ``[T_h,N,D]`` (+ normalised ``[T_h,A]`` actions,
        ``[T_h,P]`` proprio), goal slots ``[N,D]`` (+ ``[P]`` proprio). Returns ``plan``
        ``[H,A]`` (normalised), ``plan_raw`` (raw units, with action_stats), ``std``, ``cost``,
        ``slot_cost``, ``proprio_cost`` and per-iteration ``iteration_*_cost`` lists. ``seed``
        overrides the planner's CEM seed for this call (a closed loop seeds each plan)."""
    def cost(
        self,
        history: _F32,
        goal: _F32,
        candidates: _F32,
        history_actions: Optional[_F32] = None,
        history_proprio: Optional[_F32] = None,
        goal_proprio: Optional[_F32] = None,
        predicted: bool = False,
    ) -> Dict[str, Any]:
        """As ``ljepa plan score``: candidates ``[K,H,A]`` normalised -> ``cost``,
        ``slot_cost``, ``proprio_cost`` ``float64 [K]`` (+ ``predicted`` ``[K,frames,S,D]``)."""

class SlotFolder:
    """The output folder of ``ljepa extract``; usable as a ``torch.utils.data.Dataset``."""

    def __init__(self, path: _Path) -> None: ...
    def __len__(self) -> int: ...
    def __getitem__(self, i: int) -> Dict[str, Any]:
        """Demo i: ``slots`` ``[T,N,D]``, raw stacked ``actions`` ``[T,A]``, raw ``proprio``
        ``[T,P]``, and its ``task``, ``file``, ``language``, ``demo``, ``split``."""
    def indices(self, split: Optional[str] = None) -> List[int]: ...
    @property
    def action_stats(self) -> Tuple[_F32, _F32]:
        """(mean, std) of the training split's stacked actions."""
    @property
    def proprio_stats(self) -> Tuple[_F32, _F32]: ...
    @property
    def manifest(self) -> Dict[str, Any]: ...
    def windows(
        self,
        history: int,
        future: int,
        split: str = "test",
        n: Optional[int] = None,
        seed: int = 0,
    ) -> Dict[str, Any]:
        """Seeded windows as ``ljepa rollout`` / ``report`` draw them: ``history``
        ``[B,history,N,D]``, ``targets`` ``[B,future,N,D]``, normalised ``actions``
        ``[B,history+future,A]`` and ``proprio`` ``[B,history,P]``, and ``windows``."""

def report(
    slots: _Path,
    predictors: Sequence[_Path],
    horizons: Sequence[int] = (1, 3, 5, 10),
    trajectories: int = 100,
    seed: int = 0,
    out: Optional[_Path] = None,
    stride: Optional[int] = None,
    keep_history_actions: bool = False,
    reorder: bool = True,
    zero_mode: str = "raw",
    bootstrap: int = 1000,
    batch: int = 100,
    dump_rollouts: bool = False,
    dtype: str = "f32",
    device: str = "cpu",
    progress: bool = True,
) -> Dict[str, Any]:
    """The action-sensitivity report (``ljepa report``) as report.json's dict; with ``out``
    the same files are written there."""

def finetune(
    init: _Path,
    slots: _Path,
    out: _Path,
    preset: Optional[str] = None,
    *,
    resume: bool = False,
    callback: Optional[Callable[[Dict[str, Any]], None]] = None,
    progress: bool = True,
    device: str = "cpu",
    dtype: Optional[str] = None,
    pred_loss: Optional[str] = None,
    contrastive: Optional[float] = None,
    margin: Optional[float] = None,
    inverse_dynamics: Optional[float] = None,
    inv_hidden: Optional[int] = None,
    fac: bool = False,
    mask: Optional[int] = None,
    mask_mode: Optional[str] = None,
    lr: Optional[float] = None,
    action_lr: Optional[float] = None,
    weight_decay: Optional[float] = None,
    steps: Optional[int] = None,
    batch: Optional[int] = None,
    seed: Optional[int] = None,
    ema: Optional[float] = None,
    schedule: Optional[str] = None,
    warmup: Optional[int] = None,
    clip: Optional[float] = None,
    eval_every: Optional[int] = None,
    eval_horizon: Optional[int] = None,
    eval_trajectories: Optional[int] = None,
    eval_seed: Optional[int] = None,
    eval_ema: bool = False,
    eval_zero_mode: Optional[str] = None,
    eval_stride: Optional[int] = None,
    eval_keep_history_actions: bool = False,
    keep_every: Optional[int] = None,
) -> List[Dict[str, Any]]:
    """Fine-tunes as ``ljepa finetune`` (the options are its flags; None takes the preset's
    value). ``callback({step, steps, eval})`` after every step; an exception it raises stops the
    run (``resume=True`` continues it). Returns the run's evaluations."""

def set_num_threads(threads: int) -> None:
    """The package's thread count (0: one per CPU). No number depends on it."""

def get_num_threads() -> int: ...
def kernel_name(dtype: str = "f32") -> str:
    """The matrix-product kernel a dtype runs on this CPU."""

class LiberoFile:
    """A LIBERO task file (released, OpenVLA no-noops, or ``ljepa synth``'s), opened and checked
    as ``ljepa extract`` opens it."""

    def __init__(self, path: _Path) -> None: ...
    @property
    def path(self) -> str: ...
    @property
    def task(self) -> str: ...
    @property
    def language(self) -> str: ...
    @property
    def variant(self) -> str:
        """"released" or "derived" (OpenVLA-style regenerated files)."""
    @property
    def image_hw(self) -> Tuple[int, int]: ...
    @property
    def demos(self) -> List[Dict[str, Any]]:
        """[{index, key, steps}] in number order."""
    def __len__(self) -> int: ...
    def read(
        self,
        demo: int,
        frameskip: int = 4,
        flip: str = "none",
        action_offset: Optional[int] = None,
    ) -> Dict[str, Any]:
        """Demo number ``demo`` with ``extract``'s alignment: ``rgb`` ``uint8 [T',H,W,3]`` of the
        kept frames (flip "none": as stored, which ``Encoder``'s default flip expects),
        ``frames`` (their raw indices), raw ``actions`` ``float64 [T,7]`` and ``proprio``
        ``[T,8]``, ``steps``."""

def demo_seed(seed: int, file_name: str, demo: int) -> int:
    """The slot-initialisation seed ``ljepa extract --seed seed`` gives a demo."""

def write_robomimic(
    slots: _Path, data: _Path, out: _Path, key: str = "slots", force: bool = False
) -> List[str]:
    """Writes the extraction folder ``slots`` as ``data/demo_<i>/obs/<key>`` of a sidecar of each
    LIBERO task file under ``data`` (a folder, or one task file), in ``out`` (as ``ljepa
    robomimic``). The sidecar links every dataset of the task file (HDF5 external links); the
    slots are float32 ``[T, N*D]``, one row per raw step: step t holds the slots of kept frame
    ``K * (t // K)`` (clamped to the last kept frame), recorded in ``data/demo_<i>/<key>_frame_index``.
    Refuses (``InputError``) slots and data that do not match, and existing outputs unless
    ``force``. Returns the written paths."""

class SynthEpisode:
    """One episode of ``ljepa synth``'s tabletop world, drawn as ``ljepa plan closed-loop --seed
    seed`` draws its episode ``episode``: task ``episode % tasks``, its initial scene, and the goal
    the scripted expert reaches in ``demo_steps`` steps. ``ljepa.env.TabletopEnv`` wraps it."""

    def __init__(
        self, seed: int = 0, episode: int = 0, tasks: int = 5, demo_steps: int = 80,
        image_size: int = 128,
    ) -> None: ...
    @staticmethod
    def dataset(
        seed: int = 0, episode: int = 0, tasks: int = 5, goal_offset: int = 25,
        demo_min_steps: int = 64, demo_max_steps: int = 88, tolerance: float = 0.03,
        image_size: int = 128, budget: int = 50,
    ) -> "SynthEpisode":
        """Episode ``episode`` of seed ``seed`` as ``ljepa plan closed-loop`` (the public
        ``--protocol dataset``, with these settings) draws it: a held-out demo, a start at least
        ``goal_offset`` steps before its end, the goal the demo's state ``goal_offset`` steps on;
        a start within ``tolerance`` of its goal is drawn again."""
    @property
    def demo_steps(self) -> Optional[int]:
        """The public protocol's held-out demo length (None for an expert-final episode)."""
    @property
    def start_step(self) -> Optional[int]:
        """The public protocol's start step in its demo (None for an expert-final episode)."""
    @property
    def redraws(self) -> Optional[int]:
        """The draws rejected for starting solved (None for an expert-final episode)."""
    @property
    def expert_actions(self) -> Optional[List[List[float]]]:
        """The demo's own raw actions from the start, one per step of the budget: the
        expert-replay row's policy (None for an expert-final episode)."""
    @property
    def task(self) -> int: ...
    @property
    def steps(self) -> int: ...
    @property
    def initial_distance(self) -> float:
        """The task's object's distance to its goal position at the start (m)."""
    @property
    def goal_proprio(self) -> List[float]:
        """The goal state's proprio [8], raw."""
    def step(self, action: Sequence[float]) -> None:
        """One raw action [7] (Δx, Δy, Δz, rotation (3), gripper), each clamped to [-1, 1]."""
    def distance(self) -> float:
        """The task's object's distance to its goal position now (m)."""
    def render(self, stored: bool = False) -> _U8:
        """The agent view ``uint8 [S,S,3]``: upright, or in LIBERO's stored row order."""
    def goal_image(self, stored: bool = False) -> _U8:
        """The goal frame (the expert demo's last; in the public protocol the held-out demo's
        ``goal_offset`` steps after the start), upright or stored."""
    def proprio(self) -> List[float]:
        """The robot's proprio [8], raw: end-effector position, axis-angle, two finger joints."""
