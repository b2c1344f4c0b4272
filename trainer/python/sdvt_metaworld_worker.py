"""The Python half of a Meta-World v3 worker process of sdvt-train.

`sdvt-train metaworld-worker` embeds this module through pyo3 and forwards binary frames from
its stdin to `Worker.handle`; every answer goes back on its stdout. The worker hosts a few
environment slots of one benchmark (ML1/<task>, ML10 or ML45), all built from the benchmark
object, so the benchmark seed alone fixes the 50 goal variants of every task class.

The frames and their payloads are described once, in trainer/src/metaworld/frame.rs; `Op` and
`Status` below are its two tables (a Rust test compares them). Errors never escape `handle`:
they come back as status RAISED with the Python traceback.
"""

import enum
import importlib.metadata
import json
import os
import pickle
import struct
import traceback
from collections import OrderedDict

import numpy as np

REQUIRED_METAWORLD = "3.1.1"
EXPECTED_MUJOCO = "3.3.0"
INSTALL_HINT = (
    "install the pinned packages into the project venv: `bash tools/setup.sh`, or "
    f"`python -m pip install metaworld=={REQUIRED_METAWORLD} mujoco=={EXPECTED_MUJOCO}`"
)
OBS_DIM = 39
ACTION_DIM = 4
NUM_VARIANTS = 50
GOAL_DIMS = slice(36, 39)


class Op(enum.IntEnum):
    """What a request asks of the worker."""

    INIT = 0
    SET_TASK = 1
    RESET = 2
    STEP = 3
    CRASH = 9


class Status(enum.IntEnum):
    """How the worker answered."""

    OK = 0
    RAISED = 1


def package_version(name):
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def import_metaworld():
    found = package_version("metaworld")
    if found is None:
        raise RuntimeError(f"the Python package `metaworld` is not installed; {INSTALL_HINT}")
    if found != REQUIRED_METAWORLD:
        raise RuntimeError(f"metaworld {found} is installed, this build needs {REQUIRED_METAWORLD}; {INSTALL_HINT}")
    import metaworld

    return metaworld


def build_benchmark(metaworld, name, seed):
    if name == "ML10":
        return metaworld.ML10(seed=seed)
    if name == "ML45":
        return metaworld.ML45(seed=seed)
    if name.startswith("ML1/"):
        task = name[len("ML1/") :]
        if task not in metaworld.ML1.ENV_NAMES:
            close = [t for t in metaworld.ML1.ENV_NAMES if task.lower().replace("_", "-") in t]
            raise ValueError(
                f"unknown Meta-World ML1 task `{task}` (task names are lower-case and end in -v3"
                + (f"; did you mean {', '.join(close[:5])}?" if close else "")
                + ")"
            )
        return metaworld.ML1(task, seed=seed)
    raise ValueError(f"unknown Meta-World benchmark `{name}` (ML1/<task>, ML10 or ML45)")


class Worker:
    """Environment slots of one benchmark; envs are created when a slot first needs their class."""

    def __init__(self):
        self.slots = []
        self.idle = OrderedDict()  # class name -> idle envs, least recently used first
        self.cache = 0
        self.steps = 0
        self.crash_after = int(os.environ.get("SDVT_METAWORLD_CRASH_AFTER", "0") or 0)

    def handle(self, op, payload):
        try:
            return Status.OK, self.dispatch(op, bytes(payload))
        except BaseException:  # noqa: BLE001 - everything goes back to the trainer
            return Status.RAISED, traceback.format_exc().encode()

    def dispatch(self, op, payload):
        if op == Op.INIT:
            (n,) = struct.unpack_from("<I", payload)
            return self.init(json.loads(payload[4 : 4 + n]), payload[4 + n :])
        if op == Op.SET_TASK:
            slot, task, variant = struct.unpack("<III", payload)
            self.set_task(slot, task, variant)
            return b""
        if op == Op.RESET:
            (slot,) = struct.unpack("<I", payload)
            return self.reset(slot)
        if op == Op.STEP:
            return self.step(payload)
        if op == Op.CRASH:
            raise RuntimeError("crash requested by the trainer (test hook)")
        raise ValueError(f"unknown worker op {op}")

    def init(self, request, task_lists):
        """Set up the slots. `task_lists` is empty for the first worker, which builds the
        benchmark from its seed and sends its task lists back (pickled) for the others, since
        building ML45 takes about 40 s of CPU."""
        metaworld = import_metaworld()
        self.reward_version = request["reward_version"]
        if self.reward_version not in ("v1", "v2"):
            raise ValueError(f"reward version `{self.reward_version}` (Meta-World v3 has v1 and v2, default v2)")
        self.seed = int(request["seed"])
        self.env_seed = int(request.get("env_seed", self.seed))
        built = not task_lists
        if built:
            bench = build_benchmark(metaworld, request["benchmark"], self.seed)
            splits = []
            for classes, tasks in (
                (bench.train_classes, bench.train_tasks),
                (bench.test_classes, bench.test_tasks),
            ):
                splits.append([(name, cls, [t for t in tasks if t.env_name == name]) for name, cls in classes.items()])
            task_lists = pickle.dumps((request["benchmark"], self.seed, splits))
        benchmark, seed, splits = pickle.loads(task_lists)
        if (benchmark, seed) != (request["benchmark"], self.seed):
            raise RuntimeError(
                f"task lists of {benchmark} seed {seed} sent for {request['benchmark']} seed {self.seed}"
            )
        self.tasks = []  # (class name, class, its 50 variants), train classes then test
        names = []
        for split in splits:
            for name, _cls, variants in split:
                if len(variants) != NUM_VARIANTS:
                    raise RuntimeError(f"{name}: {len(variants)} goal variants, expected {NUM_VARIANTS}")
            self.tasks.extend(split)
            names.append([name for name, _cls, _variants in split])
        self.slots = [None] * int(request["slots"])
        self.cache = int(request.get("cache", len(self.slots) + 2))
        import mujoco

        info = {
            "train_tasks": names[0],
            "test_tasks": names[1],
            "obs_dim": OBS_DIM,
            "action_dim": ACTION_DIM,
            "num_variants": NUM_VARIANTS,
            "versions": {
                "metaworld": package_version("metaworld"),
                "mujoco": mujoco.__version__,
                "metaworld_reward_version": self.reward_version,
                "gymnasium": package_version("gymnasium") or "none",
                "numpy": np.__version__,
            },
            "pid": os.getpid(),
        }
        text = json.dumps(info).encode()
        return struct.pack("<I", len(text)) + text + (task_lists if built else b"")

    def take_env(self, name, cls):
        envs = self.idle.get(name)
        if envs:
            env = envs.pop()
            if not envs:
                del self.idle[name]
            return env
        env = cls(reward_function_version=self.reward_version)
        # Nothing should draw from the global np.random: goals come frozen from the task.
        env.seeded_rand_vec = True
        env.seed(self.env_seed)
        return env

    def give_back(self, name, env):
        self.idle.setdefault(name, []).append(env)
        self.idle.move_to_end(name)
        while sum(len(v) for v in self.idle.values()) > self.cache:
            oldest = next(iter(self.idle))
            self.idle[oldest].pop(0).close()
            if not self.idle[oldest]:
                del self.idle[oldest]

    def set_task(self, slot, task, variant):
        name, cls, variants = self.tasks[task]
        if variant >= len(variants):
            raise ValueError(f"variant {variant} out of range for {name} (0..{len(variants) - 1})")
        held = self.slots[slot]
        if held is not None and held[0] != name:
            self.give_back(held[0], held[1])
            held = None
        env = held[1] if held is not None else self.take_env(name, cls)
        env.set_task(variants[variant])
        if not env._partially_observable:
            raise RuntimeError(f"{name} variant {variant}: the task is not partially observable (goal visible)")
        self.slots[slot] = (name, env)

    def env(self, slot):
        held = self.slots[slot]
        if held is None:
            raise RuntimeError(f"slot {slot} has no task")
        return held

    def reset(self, slot):
        name, env = self.env(slot)
        obs, _ = env.reset()
        check_goal_hidden(name, obs)
        return np.asarray(obs, dtype="<f4").tobytes()

    def step(self, payload):
        actions = np.frombuffer(payload, dtype="<f4").reshape(len(self.slots), ACTION_DIM)
        n = len(self.slots)
        obs = np.empty((n, OBS_DIM), dtype="<f4")
        rewards = np.empty(n, dtype="<f4")
        success = np.empty(n, dtype="<f4")
        for i in range(n):
            name, env = self.env(i)
            o, r, terminated, _truncated, info = env.step(actions[i])
            if terminated:
                raise RuntimeError(f"{name}: the env terminated an episode (no early termination here)")
            check_goal_hidden(name, o)
            obs[i] = o
            rewards[i] = r
            success[i] = float(info["success"])
        self.steps += 1
        if self.crash_after and self.steps >= self.crash_after:
            raise RuntimeError(f"SDVT_METAWORLD_CRASH_AFTER={self.crash_after}: simulated failure (test hook)")
        return obs.tobytes() + rewards.tobytes() + success.tobytes()


def check_goal_hidden(name, obs):
    if np.any(obs[GOAL_DIMS] != 0.0):
        raise RuntimeError(f"{name}: the goal is visible in the observation ({obs[GOAL_DIMS]})")


WORKER = Worker()


def handle(op, payload):
    return WORKER.handle(op, payload)
