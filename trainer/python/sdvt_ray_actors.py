"""Meta-World workers as Ray actors (sdvt-train --ray-address; docs/ray.md).

The trainer embeds this module through pyo3 and becomes a Ray driver. Each actor runs the
worker module itself (trainer/python/sdvt_metaworld_worker.py, sent as source text, so nodes
need Meta-World and Ray but no sdvt files) and answers the same frames as a worker process:
`handle(op, payload) -> (status, answer)`, one call per request, so a step is one call per
actor for all of its slots. A call whose actor or node died answers LOST instead of raising;
the trainer then replaces the actor and replays its requests (trainer/src/metaworld/ray.rs).
"""

import sys
import types

# Beside the frame protocol's statuses OK and RAISED (trainer/src/metaworld/frame.rs): the
# actor is gone, and the request was not answered.
LOST = 2


def connect(address, python):
    """Join the cluster at `address` ("local": start one on this machine). `python` is the
    interpreter Ray starts workers with when it starts a cluster itself; the embedding binary
    is not one."""
    sys.executable = python
    if not getattr(sys, "argv", None):
        sys.argv = ["sdvt-train"]
    import ray

    if not ray.is_initialized():
        ray.init(address=None if address == "local" else address, log_to_driver=False)
    # This module exists only inside the trainer: actors get its classes by value.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    return ray.get_runtime_context().gcs_address


class EnvActor:
    """One worker's slots on some node of the cluster."""

    def __init__(self, worker_source):
        module = types.ModuleType("sdvt_metaworld_worker")
        exec(compile(worker_source, "sdvt_metaworld_worker.py", "exec"), module.__dict__)  # noqa: S102
        self.worker = module.Worker()

    def handle(self, op, payload):
        status, answer = self.worker.handle(op, payload)
        return int(status), bytes(answer)


def start(worker_source, cpus):
    """A new actor, placed by Ray's scheduler (spread over the nodes)."""
    import ray

    actor = ray.remote(EnvActor).options(num_cpus=cpus, max_restarts=0, scheduling_strategy="SPREAD")
    return actor.remote(worker_source)


def submit(actor, op, payload):
    return actor.handle.remote(op, payload)


def wait(ref):
    """The answer to a submitted request: (status, bytes), LOST if the actor or its node died."""
    import ray

    try:
        return ray.get(ref)
    except (ray.exceptions.RayActorError, ray.exceptions.WorkerCrashedError, ray.exceptions.ObjectLostError) as error:
        return LOST, str(error).encode()


def shutdown():
    """Leave the cluster (and stop the one `local` started) before the trainer exits: Ray's
    threads must not outlive the process's own teardown."""
    import ray

    ray.shutdown()


def kill(actor):
    import ray

    ray.kill(actor, no_restart=True)
