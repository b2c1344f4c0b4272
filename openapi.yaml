openapi: 3.1.0
info:
  title: sdvt-server REST API
  version: 1.0.0
  summary: Server-side SDVT belief sessions, trajectory compositions, models, health and metrics.
  description: |
    The REST transport of `sdvt-server` (the gRPC service `sdvt.v1.PolicyService` in
    `proto/sdvt/v1/policy.proto` offers the same operations). A session is one meta-episode:
    the server keeps the GRU hidden state, the last raw action, the cached belief, the
    session's random stream, counters, the step sequence number and an epoch.

    Step kinds (the client owns rollout boundaries; the server appends the rollout-end flag):
    * first: `obs = s_0`, `episode_start: true`, no reward;
    * ordinary: `obs = s_t`, `reward = r_t`;
    * rollout end: `obs = s'_0` (after the reset), `reward = r_H`, `terminal_obs = s_H`,
      `episode_start: true`;
    * final: `reward = r_H`, `terminal_obs = s_H`, `final: true`, no obs; no action is returned;
    * act only: `obs = s`, `act_only: true`, nothing else: an action on `s` from the current
      belief, nothing encoded, nothing but the session's random stream moves (not before the
      first step).
    A rollout end may carry `terminal_obs_missing: true` instead of `terminal_obs` (an
    environment whose autoreset dropped s_H): `s'_0` is encoded in its place.

    Every step carries the epoch and the sequence number the client expects (0, 1, 2, ...).
    Request bodies are JSON and refuse unknown fields. Errors are
    `{"error": {"code", "message", "field"}}` with the gRPC code name: INVALID_ARGUMENT (400),
    NOT_FOUND (404), FAILED_PRECONDITION (409), RESOURCE_EXHAUSTED (429 for the session cap,
    413 for a body over `--max-message-bytes`), UNAUTHENTICATED (401).

    When the server runs with `--token`, every endpoint except `/healthz` and `/readyz`
    requires `Authorization: Bearer <token>`. Every response carries `x-request-id` (the
    client's, if it sent one).
servers:
  - url: http://127.0.0.1:8080
security:
  - bearer: []
paths:
  /healthz:
    get:
      operationId: healthz
      summary: Liveness.
      security: []
      responses:
        "200":
          description: The process is up.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Health" }
  /readyz:
    get:
      operationId: readyz
      summary: Readiness (models loaded, not shutting down).
      security: []
      responses:
        "200":
          description: Ready to serve.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Ready" }
        "503":
          description: Shutting down.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Ready" }
  /metrics:
    get:
      operationId: metrics
      summary: Prometheus metrics (OpenMetrics text 1.0.0).
      responses:
        "200":
          description: Active sessions, steps, batch sizes, queue waits, latencies, errors by code.
          content:
            application/openmetrics-text:
              schema: { type: string }
        "401": { $ref: "#/components/responses/Unauthenticated" }
  /v1/models:
    get:
      operationId: listModels
      summary: The served models.
      responses:
        "200":
          description: Every served model.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/ModelList" }
        "401": { $ref: "#/components/responses/Unauthenticated" }
  /v1/models/{id}:
    get:
      operationId: getModel
      summary: One model.
      parameters:
        - $ref: "#/components/parameters/ModelId"
      responses:
        "200":
          description: The model.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/ModelInfo" }
        "400": { $ref: "#/components/responses/InvalidArgument" }
        "401": { $ref: "#/components/responses/Unauthenticated" }
        "404": { $ref: "#/components/responses/NotFound" }
  /v1/models/{id}:reload:
    post:
      operationId: reloadModel
      summary: Reload one model's checkpoint directory.
      description: |
        New sessions get the reloaded weights; open sessions keep the weights they started
        with until they close. A checkpoint that fails verification is refused (409) and the
        model keeps serving the last good one.
      parameters:
        - $ref: "#/components/parameters/ModelId"
      responses:
        "200":
          description: The model as now served.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/ModelInfo" }
        "400": { $ref: "#/components/responses/InvalidArgument" }
        "401": { $ref: "#/components/responses/Unauthenticated" }
        "404": { $ref: "#/components/responses/NotFound" }
        "409": { $ref: "#/components/responses/FailedPrecondition" }
  /v1/compositions:
    post:
      operationId: computeComposition
      summary: Per-step beliefs and the final subtask composition of a recorded trajectory.
      description: |
        Replays the trajectory (one meta-episode of step records, with the raw actions taken)
        through the model with the session seed `seed` and returns one belief per record, the
        final omega and the heaviest subtasks. MAML and PEARL models have no subtasks: their
        compositions are refused (409).
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: "#/components/schemas/CompositionRequest" }
      responses:
        "200":
          description: The beliefs.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/CompositionResponse" }
        "400": { $ref: "#/components/responses/InvalidArgument" }
        "401": { $ref: "#/components/responses/Unauthenticated" }
        "404": { $ref: "#/components/responses/NotFound" }
        "408": { $ref: "#/components/responses/RequestTimeout" }
        "409": { $ref: "#/components/responses/FailedPrecondition" }
        "413": { $ref: "#/components/responses/PayloadTooLarge" }
        "500": { $ref: "#/components/responses/Internal" }
  /v1/sessions:
    post:
      operationId: createSession
      summary: Start a session (one meta-episode).
      requestBody:
        required: false
        content:
          application/json:
            schema: { $ref: "#/components/schemas/CreateSessionRequest" }
      responses:
        "200":
          description: The new session, at epoch 1, with its prior belief.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/CreateSessionResponse" }
        "400": { $ref: "#/components/responses/InvalidArgument" }
        "401": { $ref: "#/components/responses/Unauthenticated" }
        "404": { $ref: "#/components/responses/NotFound" }
        "408": { $ref: "#/components/responses/RequestTimeout" }
        "429": { $ref: "#/components/responses/TooManySessions" }
  /v1/sessions:restore:
    post:
      operationId: restoreSession
      summary: Recreate a session from a snapshot (on this or another server).
      description: |
        The session keeps its id; its epoch is one above the snapshot's (and above that of an
        open session with the same id), so clients still on an older epoch are refused.
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: "#/components/schemas/RestoreRequest" }
      responses:
        "200":
          description: The restored session.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/RestoreResponse" }
        "400": { $ref: "#/components/responses/InvalidArgument" }
        "401": { $ref: "#/components/responses/Unauthenticated" }
        "404": { $ref: "#/components/responses/NotFound" }
        "408": { $ref: "#/components/responses/RequestTimeout" }
        "409": { $ref: "#/components/responses/FailedPrecondition" }
        "429": { $ref: "#/components/responses/TooManySessions" }
  /v1/sessions/{id}:
    get:
      operationId: getSession
      summary: A session's counters, sequence number, epoch and cached belief.
      parameters:
        - $ref: "#/components/parameters/SessionId"
      responses:
        "200":
          description: The session.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/SessionInfo" }
        "400": { $ref: "#/components/responses/InvalidArgument" }
        "401": { $ref: "#/components/responses/Unauthenticated" }
        "404": { $ref: "#/components/responses/NotFound" }
        "409": { $ref: "#/components/responses/FailedPrecondition" }
    delete:
      operationId: closeSession
      summary: Close a session (it answers 409 for one TTL, then 404).
      parameters:
        - $ref: "#/components/parameters/SessionId"
      responses:
        "200":
          description: The session's final counters.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/CloseResponse" }
        "400": { $ref: "#/components/responses/InvalidArgument" }
        "401": { $ref: "#/components/responses/Unauthenticated" }
        "404": { $ref: "#/components/responses/NotFound" }
        "409": { $ref: "#/components/responses/FailedPrecondition" }
  /v1/sessions/{id}/steps:
    post:
      operationId: step
      summary: One environment step of the session (see the step kinds above).
      parameters:
        - $ref: "#/components/parameters/SessionId"
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: "#/components/schemas/StepRequest" }
      responses:
        "200":
          description: The action to send (clipped to [-1, 1]) and the raw one, the belief, counters.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/StepResponse" }
        "400": { $ref: "#/components/responses/InvalidArgument" }
        "401": { $ref: "#/components/responses/Unauthenticated" }
        "404": { $ref: "#/components/responses/NotFound" }
        "408": { $ref: "#/components/responses/RequestTimeout" }
        "409": { $ref: "#/components/responses/FailedPrecondition" }
        "413": { $ref: "#/components/responses/PayloadTooLarge" }
        "500": { $ref: "#/components/responses/Internal" }
  /v1/sessions/{id}/snapshot:
    post:
      operationId: snapshotSession
      summary: The whole session state as bytes (base64).
      parameters:
        - $ref: "#/components/parameters/SessionId"
      responses:
        "200":
          description: The snapshot and the session's epoch.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/SnapshotResponse" }
        "400": { $ref: "#/components/responses/InvalidArgument" }
        "401": { $ref: "#/components/responses/Unauthenticated" }
        "404": { $ref: "#/components/responses/NotFound" }
        "409": { $ref: "#/components/responses/FailedPrecondition" }
components:
  securitySchemes:
    bearer:
      type: http
      scheme: bearer
  parameters:
    ModelId:
      name: id
      in: path
      required: true
      schema: { type: string, pattern: "^[A-Za-z0-9._-]+$", minLength: 1, maxLength: 128 }
    SessionId:
      name: id
      in: path
      required: true
      description: The 32-hex-digit session id.
      schema: { type: string }
  responses:
    InvalidArgument:
      description: INVALID_ARGUMENT (bad shapes, NaN/Inf, values beyond the server's --max-abs-obs / --max-abs-reward (default 1e6; the field names the index, e.g. obs[4]), bad step fields, unknown JSON fields, malformed JSON, a model name that is not 1-128 of [A-Za-z0-9._-]).
      content:
        application/json:
          schema: { $ref: "#/components/schemas/Error" }
    NotFound:
      description: NOT_FOUND (unknown or expired session, unknown model, unknown endpoint).
      content:
        application/json:
          schema: { $ref: "#/components/schemas/Error" }
    FailedPrecondition:
      description: FAILED_PRECONDITION (closed session, duplicate / out-of-order / concurrent step, stale epoch, finished meta-episode, unloadable checkpoint).
      content:
        application/json:
          schema: { $ref: "#/components/schemas/Error" }
    RequestTimeout:
      description: DEADLINE_EXCEEDED (the request body stopped arriving for longer than the server's --body-timeout-ms, default 30 s).
      content:
        application/json:
          schema: { $ref: "#/components/schemas/Error" }
    TooManySessions:
      description: RESOURCE_EXHAUSTED (the session cap).
      content:
        application/json:
          schema: { $ref: "#/components/schemas/Error" }
    PayloadTooLarge:
      description: RESOURCE_EXHAUSTED (the body is over the size limit).
      content:
        application/json:
          schema: { $ref: "#/components/schemas/Error" }
    Internal:
      description: INTERNAL (e.g. the model's output for this step is not finite; the session keeps its previous state and still expects the same seq).
      content:
        application/json:
          schema: { $ref: "#/components/schemas/Error" }
    Unauthenticated:
      description: UNAUTHENTICATED (a token is configured and the request lacks it or has a wrong one).
      headers:
        WWW-Authenticate:
          schema: { type: string, const: Bearer }
      content:
        application/json:
          schema: { $ref: "#/components/schemas/Error" }
  schemas:
    Error:
      type: object
      additionalProperties: false
      required: [error]
      properties:
        error:
          type: object
          additionalProperties: false
          required: [code, message, field]
          properties:
            code:
              type: string
              enum: [INVALID_ARGUMENT, NOT_FOUND, FAILED_PRECONDITION, RESOURCE_EXHAUSTED, UNAUTHENTICATED, UNAVAILABLE, INTERNAL, UNIMPLEMENTED, DEADLINE_EXCEEDED]
            message: { type: string, minLength: 1 }
            field:
              description: The request field the error is about (`obs`, `seq`, `trajectory[3].obs`, ...), or null.
              type: [string, "null"]
    Health:
      type: object
      additionalProperties: false
      required: [status]
      properties:
        status: { type: string, const: ok }
    Ready:
      type: object
      additionalProperties: false
      required: [status, models, sessions]
      properties:
        status: { type: string, enum: [ready, not ready] }
        models: { type: integer, minimum: 0 }
        sessions: { type: integer, minimum: 0 }
    Floats:
      type: array
      items: { type: number }
    Observation:
      description: Every value finite and at most the server's --max-abs-obs in magnitude (default 1e6; docs/serving.md, "Numeric ranges"); its length is the model's observation dims.
      type: array
      items: { type: number, minimum: -1000000, maximum: 1000000 }
    Reward:
      description: Finite and at most the server's --max-abs-reward in magnitude (default 1e6).
      type: number
      minimum: -1000000
      maximum: 1000000
    RawAction:
      description: The raw action the client's agent took; values within f32 (the server computes in f32).
      type: array
      items: { type: number, minimum: -3.4028234e+38, maximum: 3.4028234e+38 }
    Belief:
      description: |
        What the agent believes about the task. SDVT-family models fill all three; a PEARL
        model's belief is its posterior over z (omega_y empty, mu_z and logvar_z of |z| values);
        a MAML model's is empty (docs/serving.md, "MAML and PEARL sessions").
      type: object
      additionalProperties: false
      required: [omega_y, mu_z, logvar_z]
      properties:
        omega_y:
          description: The subtask composition omega (K values, summing to 1).
          $ref: "#/components/schemas/Floats"
        mu_z:
          description: The mean of the Gaussian context z (L values).
          $ref: "#/components/schemas/Floats"
        logvar_z:
          description: The log-variance of z (L values).
          $ref: "#/components/schemas/Floats"
    ModelInfo:
      type: object
      additionalProperties: false
      required: [id, checkpoint_path, checkpoint_sha256, preset, profile, obs_dim, action_dim, num_subtasks,
        latent_dim, benchmark, benchmark_seed, train_tasks, test_tasks, versions, frames, max_episode_steps,
        max_rollouts_per_task, manifest, open_sessions]
      properties:
        id: { type: string }
        checkpoint_path: { type: string }
        checkpoint_sha256: { type: string, pattern: "^[0-9a-f]{64}$" }
        preset: { type: string }
        profile: { type: string }
        obs_dim: { type: integer, minimum: 1, description: What the env gives (the flag is appended server-side). }
        action_dim: { type: integer, minimum: 1 }
        num_subtasks: { type: integer, minimum: 1, description: K }
        latent_dim: { type: integer, minimum: 1, description: L }
        benchmark: { type: string }
        benchmark_seed: { type: integer, minimum: 0, description: Fixes the variants; evaluators must use it. }
        train_tasks: { type: array, items: { type: string } }
        test_tasks: { type: array, items: { type: string } }
        versions: { type: object, additionalProperties: { type: string } }
        frames: { type: integer, minimum: 0 }
        max_episode_steps: { type: integer, minimum: 0 }
        max_rollouts_per_task: { type: integer, minimum: 0 }
        manifest: { type: object, description: The checkpoint's manifest.json. }
        open_sessions: { type: integer, minimum: 0 }
    ModelList:
      type: object
      additionalProperties: false
      required: [models]
      properties:
        models: { type: array, items: { $ref: "#/components/schemas/ModelInfo" } }
    CreateSessionRequest:
      type: object
      additionalProperties: false
      properties:
        model: { type: string, pattern: "^[A-Za-z0-9._-]{0,128}$", description: The model id; may be omitted (or empty) when the server serves one model. }
        seed: { type: integer, minimum: 0, maximum: 18446744073709551615, description: The session's random stream (session_seed in the README). }
        deterministic: { type: boolean, description: Act with the policy mean. }
    CreateSessionResponse:
      type: object
      additionalProperties: false
      required: [session_id, epoch, prior, model]
      properties:
        session_id: { type: string, pattern: "^[0-9a-f]{32}$" }
        epoch: { type: integer, const: 1 }
        prior:
          description: The belief the first step will report (the heads at h = 0 with the first step's noise).
          $ref: "#/components/schemas/Belief"
        model: { $ref: "#/components/schemas/ModelInfo" }
    StepRequest:
      type: object
      additionalProperties: false
      required: [epoch, seq]
      properties:
        epoch: { type: integer, minimum: 1, maximum: 18446744073709551615 }
        seq: { type: integer, minimum: 0, maximum: 18446744073709551615, description: "0 for the first step, then 1, 2, ..." }
        obs: { $ref: "#/components/schemas/Observation" }
        reward: { $ref: "#/components/schemas/Reward" }
        terminal_obs: { $ref: "#/components/schemas/Observation" }
        episode_start: { type: boolean }
        final: { type: boolean }
        act_only: { type: boolean }
        terminal_obs_missing: { type: boolean }
    StepResponse:
      type: object
      additionalProperties: false
      required: [session_id, seq, action, action_raw, belief, steps, rollouts, finished]
      properties:
        session_id: { type: string }
        seq: { type: integer, minimum: 0 }
        action:
          description: Clipped to [-1, 1] (send this to the env); empty after the final step.
          type: array
          items: { type: number, minimum: -1, maximum: 1 }
        action_raw:
          description: Unclipped (what the agent encodes next); empty after the final step.
          $ref: "#/components/schemas/Floats"
        belief: { $ref: "#/components/schemas/Belief" }
        steps: { type: integer, minimum: 0, description: Transitions encoded so far. }
        rollouts: { type: integer, minimum: 0, description: Rollout ends seen so far. }
        finished: { type: boolean, description: True after the final step. }
    SessionInfo:
      type: object
      additionalProperties: false
      required: [session_id, model, checkpoint_sha256, epoch, next_seq, steps, rollouts, finished, deterministic,
        belief, idle_seconds]
      properties:
        session_id: { type: string }
        model: { type: string }
        checkpoint_sha256: { type: string, pattern: "^[0-9a-f]{64}$" }
        epoch: { type: integer, minimum: 1 }
        next_seq: { type: integer, minimum: 0 }
        steps: { type: integer, minimum: 0 }
        rollouts: { type: integer, minimum: 0 }
        finished: { type: boolean }
        deterministic: { type: boolean }
        belief:
          description: The cached belief of the last step; null before the first step.
          oneOf:
            - $ref: "#/components/schemas/Belief"
            - type: "null"
        idle_seconds: { type: number, minimum: 0, description: Since the last creation, restore or step. }
    SnapshotResponse:
      type: object
      additionalProperties: false
      required: [snapshot, epoch]
      properties:
        snapshot: { type: string, contentEncoding: base64, description: Versioned snapshot bytes (SDVTSNAP format 2, signed with the server's --snapshot-key; docs/serving.md). }
        epoch: { type: integer, minimum: 1 }
    RestoreRequest:
      type: object
      additionalProperties: false
      required: [snapshot]
      properties:
        snapshot: { type: string, contentEncoding: base64, minLength: 1, description: "Bytes a server with the same --snapshot-key wrote (SnapshotResponse); anything else is refused (400)." }
    RestoreResponse:
      type: object
      additionalProperties: false
      required: [session_id, epoch, next_seq]
      properties:
        session_id: { type: string }
        epoch: { type: integer, minimum: 2 }
        next_seq: { type: integer, minimum: 0 }
    CloseResponse:
      type: object
      additionalProperties: false
      required: [steps, rollouts]
      properties:
        steps: { type: integer, minimum: 0 }
        rollouts: { type: integer, minimum: 0 }
    StepRecord:
      type: object
      additionalProperties: false
      description: >-
        One step of a trajectory as the client sent it, with the raw action it took after it:
        `action` is required on every record but a final one, and a final record has none.
      properties:
        obs: { $ref: "#/components/schemas/Observation" }
        reward: { $ref: "#/components/schemas/Reward" }
        terminal_obs: { $ref: "#/components/schemas/Observation" }
        episode_start: { type: boolean }
        final: { type: boolean }
        act_only: { type: boolean }
        terminal_obs_missing: { type: boolean }
        action: { $ref: "#/components/schemas/RawAction" }
      if: { required: [final], properties: { final: { const: true } } }
      then: { not: { required: [action] } }
      else: { required: [action] }
    CompositionRequest:
      type: object
      additionalProperties: false
      required: [trajectory]
      properties:
        model: { type: string, pattern: "^[A-Za-z0-9._-]{0,128}$", description: As in CreateSessionRequest. }
        trajectory: { type: array, minItems: 1, maxItems: 20000, items: { $ref: "#/components/schemas/StepRecord" }, description: "At most the server's --max-trajectory-steps records (default 20000). It may stop anywhere: a final record is not needed, the beliefs are those of the records given." }
        seed: { type: integer, minimum: 0, maximum: 18446744073709551615, default: 0, description: "The session seed the trajectory was played with (its noise stream); absent - 0." }
        top: { type: integer, minimum: 0, maximum: 4294967295, description: How many top subtasks to return (0 or absent - 3). }
    CompositionResponse:
      type: object
      additionalProperties: false
      required: [beliefs, composition, top_subtasks, checkpoint_sha256]
      properties:
        beliefs: { type: array, items: { $ref: "#/components/schemas/Belief" }, description: One per step record. }
        composition: { $ref: "#/components/schemas/Floats" }
        top_subtasks:
          type: array
          items:
            type: object
            additionalProperties: false
            required: [index, weight]
            properties:
              index: { type: integer, minimum: 0 }
              weight: { type: number }
        checkpoint_sha256:
          type: string
          pattern: "^[0-9a-f]{64}$"
          description: The checkpoint that computed the beliefs (compare it with the one that played the trajectory).
