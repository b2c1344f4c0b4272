"""sdvt_client: drive environments against sdvt-server's belief sessions over gRPC.

- `rollout(task)`: one meta-episode of a Meta-World v3 task (or a Gymnasium env), MCAP-logged
  when `mcap_path` is given; `rollout_vector(vec_env)`: one per sub-env of a Gymnasium
  VectorEnv (Meta-World's own included), their sessions stepped as one batch;
- `evaluate(...)`: a benchmark split under the paper's protocol or Meta-World v3's, over
  processes or a Ray cluster;
- `composition(trajectory | mcap_path)`: the subtask composition the model infers;
- `Client` / `Session`: the step protocol itself (`AsyncClient` / `AsyncSession`: the same over
  asyncio); `SessionBatch` (`AsyncSessionBatch`): N sessions stepped with arrays, one round
  trip per step of all N; `read_mcap`: logs back into numpy arrays;
  `LocalServer`: an sdvt-server process on free loopback ports.
"""

__version__ = "0.1.0"

from .aio import AsyncClient, AsyncSession, AsyncSessionBatch
from .batch import BatchResult, BatchStepError, SessionBatch
from .client import Belief, Client, ModelInfo, Session, StepResult
from .composition import Composition, composition
from .errors import SdvtError
from .eval_table import EvalTable
from .evaluate import evaluate
from .local_server import LocalServer
from .mcap_log import McapRecorder, Recording, read_mcap
from .rollout import RolloutResult, rollout
from .seeds import session_seed
from .vector import rollout_vector

__all__ = [
    "AsyncClient",
    "AsyncSession",
    "AsyncSessionBatch",
    "BatchResult",
    "BatchStepError",
    "Belief",
    "Client",
    "Composition",
    "EvalTable",
    "LocalServer",
    "McapRecorder",
    "ModelInfo",
    "Recording",
    "RolloutResult",
    "SdvtError",
    "Session",
    "SessionBatch",
    "StepResult",
    "composition",
    "evaluate",
    "read_mcap",
    "rollout",
    "rollout_vector",
    "session_seed",
]
