"""Actor and learner as Ray actors, for many machines (HIL-SERL Section 3.2, Fig. 2). Optional.

The two roles of Fig. 2 as classes that Ray runs as actors (``minihil.ray_cluster`` is the command
that starts and watches them; ``pip install -e '.[ray]'``): ``LearnerRole``, one Ray actor owning
the buffers, the agent and the run folder (a train run whose loop is ``serve``), and
``ActorRole``, N Ray actors on any node, each owning an env, a scripted human (or none) and a
policy copy (``minihil.actor.Actor``), pulling parameter snapshots and pushing TransitionBatch
messages: the messages of ``minihil.actor``, in the frames of ``minihil.frames``.

What Ray gives: the cluster (nodes join with ``ray start``), scheduling the actors onto its nodes,
restarting an actor that dies (``max_restarts``), and carrying bytes between processes.

What minihil keeps doing itself, as ``minihil.transport`` does over a socket:
* every value between the Ray actors is a frame, the bytes of ``frames.make_frame`` (an npz,
  never pickle), checked on receipt with ``frames.read_frame``; a malformed frame is refused
  (``FrameError`` to its sender, recorded in the learner's status) and the learner keeps serving.
  (Ray itself pickles the call around those bytes: a Ray cluster must be on a trusted network, as
  Ray's documentation says; minihil adds no key of its own.)
* acks: each batch frame has a sequence number per actor, and the learner acknowledges it with
  the number of transitions it took; a batch is counted once even if it is sent again (after a
  timeout, say): a resend of the last counted batch is acknowledged again and not counted.
* the budget: the learner takes exactly ``--steps`` transitions (the last batch is cut to fit).
* timeouts on every ``ray.get``; a push not answered in time is sent again (and counted once).
* sessions: each hello opens a new session of that actor id, and a batch of an older session (a
  push of a process that died before its restart said hello) is refused.

The learner's loop (``LearnerRole.serve``) is ``loop.learn`` seen from the learner's side: it
takes the batches the actors pushed, in the order they came, routes them, runs ``--utd`` updates
per transition received, and publishes a snapshot every ``--sync-every`` transitions. A push only
queues a batch (it returns at once), so the actors do not wait for updates, unless the queue holds
``QUEUE_MESSAGES`` batches: then the answer is "busy" and the actor sends the batch again shortly
(the learner sets the pace that ``--utd`` asks of it). A Ray run is not repeatable from its
seed: the actors and the learner interleave as the machines schedule them.
Actor ``i`` draws its streams from ``SeedSequence([seed, i + 1, transitions received when it said
hello])``, so two actors (or an actor restarted by Ray) never replay the same episode seeds.

Only this module and ``minihil.ray_cluster`` import ``ray``, inside functions, when a Ray run
starts (``import_ray``: an ImportError naming the extra when Ray is missing).
"""
import json
import queue
import sys
import threading
import time

import numpy as np

from minihil import loop, runfolder, settings, wiring
from minihil.frames import FrameError, make_frame, read_frame, short

EXTRA = "pip install -e '.[ray]'"
QUEUE_MESSAGES = 256     # batches waiting for the learner; a push beyond this is answered "busy"
BUSY_WAIT_S = 0.05       # an actor told "busy" sends the same batch again after this long
RESENDS = 3              # an unanswered push is sent again this many times before the actor gives up
CPUS_PER_ROLE = 1        # the Ray resources each role asks for (num_cpus)
# The train command's one run, from its folder's checks to its evaluation, with the loop as an
# argument: the learner's process imports it by this name (the command imports this module, and a
# module below the commands never imports one; tests/test_train.py checks).
RUN_TRAINING = "minihil.train:run_training"


def import_ray():
    """The ``ray`` module, or an ImportError that names the extra to install."""
    try:
        import ray
    except ImportError as e:
        raise ImportError(f"--ray needs Ray, an optional extra of minihil: {EXTRA} "
                          f"(ImportError: {e})") from None
    return ray


# ----------------------------------------------------------------------------------------------
# Small pure pieces

def cut_batch(message: dict, k: int) -> dict:
    """The first ``k`` transitions of a TransitionBatch (the budget's last batch).

    A message never spans two episodes and an episode ends only at its last transition, so a cut
    batch has no finished episode: its ``episode/*`` entries become empty (E = 0).
    """
    T = len(message["action"])
    if not 0 <= k <= T:
        raise ValueError(f"cut_batch: k must be in 0..{T}, got {k}")
    if k == T:
        return message
    cut = {}
    for name, value in message.items():
        if name.startswith("episode/"):
            cut[name] = value[:0]
        elif name == "policy_version":
            cut[name] = value
        else:
            cut[name] = value[:k]  # (k, ...)
    return cut


def actor_rngs(seed: int, index: int, start: int) -> dict:
    """Actor ``index``'s random streams (``wiring.STREAMS``), apart from the learner's
    (``wiring.make_rngs(seed)``) and from every other actor's, and new after each restart
    (``start``: the transitions the learner had received when this actor said hello)."""
    children = np.random.SeedSequence([int(seed), int(index) + 1, int(start)]).spawn(len(wiring.STREAMS))
    return {name: np.random.default_rng(child) for name, child in zip(wiring.STREAMS, children)}


def config_to_json(cfg) -> str:
    """A TrainConfig as JSON text: what crosses to the Ray actors (no pickled objects of ours)."""
    import dataclasses
    return json.dumps(dataclasses.asdict(cfg))


def config_from_json(text: str):
    return settings.TrainConfig(**json.loads(text))


def last_line(e) -> str:
    """The gist of an exception's message: its last line (Ray's carry a traceback before it),
    cut to its first sentence when long."""
    lines = str(e).strip().splitlines()
    line = lines[-1] if lines else type(e).__name__
    if len(line) > 160 and ". " in line[:200]:
        line = line[:line.index(". ") + 1]
    return line[:300]


def frame_entries(**values) -> dict:
    """Scalars as the 0-d arrays a frame's message holds."""
    return {k: np.asarray(v) for k, v in values.items()}


def receive(data, kinds: tuple, what: str) -> tuple:
    """``read_frame(data)``, refusing anything but bytes and the frame types ``kinds``."""
    if not isinstance(data, (bytes, bytearray)):
        raise FrameError(f"{what}: expected the bytes of a frame, got {type(data).__name__}")
    kind, seq, actor, message = read_frame(bytes(data))
    if kind not in kinds:
        raise FrameError(f"{what}: expected a {' or '.join(kinds)} frame, got {kind!r}")
    return kind, seq, actor, message


def check_actor_id(actor: str) -> str:
    if not actor or len(actor) > 64 or not actor.isprintable():
        raise FrameError(f"an actor id must be 1..64 printable characters, got {short(actor)}")
    return actor


# ----------------------------------------------------------------------------------------------
# The learner's side (a Ray actor with a few threads: ``run`` in one, pushes in the others)

class LearnerRole:
    """Buffers, agent and run folder (a ``train`` run); frames in through ``push``, out through
    ``params``. ``run`` runs ``train``'s whole command (folder checks, demos, checkpoints,
    evaluation) with ``serve`` as its loop. Thread-safe: ``push``/``hello``/``params``/``status``
    touch only the counts (under a lock), the queue and the newest snapshot frame; the learner's
    objects belong to ``run``'s thread alone."""

    def __init__(self):
        self._lock = threading.Lock()
        self._queue = queue.Queue(QUEUE_MESSAGES)
        self.last = {}            # actor id -> (last counted seq, transitions taken from it)
        self.heard = {}           # actor id -> time.time() of its last frame
        self.sessions = {}        # actor id -> the session its last hello opened
        self.stale = 0            # batches of an older session, refused
        self.taken = {}           # actor id -> transitions taken (acknowledged) in all
        self.duplicates = 0       # resent batches acknowledged again, not counted
        self.refused = []         # reasons of every frame refused
        self.accepted = 0         # transitions in the learner or its queue (the budget's count)
        self.steps = None         # the run's budget, once known
        self.received = 0         # transitions the loop has ingested
        self.state = "starting"   # starting -> serving -> evaluating -> done | failed
        self.serving = [None, None]  # time.time() when serving began and ended (its throughput)
        self._params = make_frame("heartbeat", -1)  # the newest ParamSnapshot frame (none yet)
        self._version = -1
        self._abort = None
        self._check = None        # serving: the learner's check of a batch (``Learner.check``)
        # the updates hold the GIL for long stretches; pushes wait for it at most this long
        sys.setswitchinterval(min(sys.getswitchinterval(), 0.0005))

    # ---- the frames the actors send ----

    def hello(self, data) -> bytes:
        """A hello frame -> a welcome frame: ``seq`` is the last batch counted from that actor,
        the message holds ``received`` (transitions so far), ``params_version`` and ``session``:
        the actor's batches name themselves ``<id>@<session>``, and a batch of an older session
        (a push of a process that died before its restart said hello) is refused."""
        try:
            _, _, actor, _ = receive(data, ("hello",), "hello")
            check_actor_id(actor)
        except FrameError as e:
            self._refused(f"hello: {e}")
            raise
        with self._lock:
            self.heard[actor] = time.time()
            counted = self.last.get(actor, (0, 0))[0]
            self.sessions[actor] = session = self.sessions.get(actor, 0) + 1
            return make_frame("welcome", counted, frame_entries(received=self.accepted, session=session,
                                                                params_version=self._version))

    def push(self, data) -> bytes:
        """A batch frame -> an ack frame with ``seq`` = the batch's and the entries ``taken``
        (transitions counted from it; 0 for the budget's surplus), ``busy`` (queue full: send it
        again later), ``stop`` (the budget is reached) and ``params_version``."""
        try:
            _, seq, sender, message = receive(data, ("batch",), "push")
            actor, _, session = sender.rpartition("@")
            check_actor_id(actor)
            if actor not in self.sessions or not session.isdigit():
                raise FrameError(f"a batch from {sender!r}: expected <actor id>@<session> of an actor that said hello")
        except FrameError as e:
            self._refused(f"push: {e}")
            raise
        check = self._check
        if check is not None:  # (serving) a batch the learner could not take in is its sender's fault
            try:
                check(message)
            except ValueError as e:
                self._refused(f"push: batch {seq} from {actor!r}: {e}")
                raise FrameError(f"batch {seq} refused by the learner: {e}") from None
        with self._lock:
            if int(session) != self.sessions[actor]:
                self.stale += 1
                raise FrameError(f"a batch from session {session} of {actor!r}, which session "
                                 f"{self.sessions[actor]} replaced (a restarted actor)")
            self.heard[actor] = time.time()
            last, last_taken = self.last.get(actor, (0, 0))
            busy = False
            if seq == last:                   # a resend after a lost or late ack: same answer, no count
                self.duplicates += 1
                taken = last_taken
            elif seq < last:                  # an older batch, already acknowledged
                self.duplicates += 1
                taken = 0
            elif seq != last + 1:
                reason = f"push: batch {seq} from {actor!r} after batch {last}: batches were skipped"
                self.refused.append(reason)
                raise FrameError(reason)
            elif self.steps is None or self.state != "serving":
                busy = True                   # not serving yet (demos) or any more
                taken = 0
            else:
                taken = min(len(message["action"]), max(0, self.steps - self.accepted))
                try:
                    if taken:
                        self._queue.put_nowait(cut_batch(message, taken))
                except queue.Full:
                    busy, taken = True, 0
                if not busy:
                    self.last[actor] = (seq, taken)
                    self.accepted += taken
                    self.taken[actor] = self.taken.get(actor, 0) + taken
            stop = self.steps is not None and self.accepted >= self.steps or self.state in ("done", "failed")
            return make_frame("ack", seq, frame_entries(taken=taken, busy=busy, stop=stop,
                                                        params_version=self._version))

    def params(self) -> bytes:
        """The newest ParamSnapshot as a params frame (``seq`` its version), or a heartbeat
        frame before the first one."""
        return self._params

    def status(self) -> bytes:
        """A heartbeat frame: ``seq`` = transitions received; state, budget, counts, refusals,
        and each actor's id, transitions taken and seconds since it was last heard."""
        with self._lock:
            ids = sorted(self.heard)
            now = time.time()
            return make_frame("heartbeat", self.received, {
                **frame_entries(state=self.state, accepted=self.accepted, steps=-1 if self.steps is None else self.steps,
                                serve_seconds=((self.serving[1] or now) - self.serving[0]) if self.serving[0] else 0.0,
                                duplicates=self.duplicates, refused=len(self.refused), stale=self.stale,
                                last_refusal=self.refused[-1] if self.refused else ""),
                "actors": np.array(ids, dtype=str).reshape(len(ids)),
                "actors/taken": np.array([self.taken.get(i, 0) for i in ids], np.int64),
                "actors/silent_s": np.array([now - self.heard[i] for i in ids], np.float64)})

    def stop(self, reason: str) -> None:
        """End the run early: ``serve`` raises ``TrainingStopped(reason)`` (the last checkpoint stays)."""
        self._abort = str(reason)

    def _refused(self, reason: str) -> None:
        with self._lock:
            self.refused.append(reason)
        print(f"minihil.ray_roles: learner refused a frame ({reason}); serving on", file=sys.stderr, flush=True)

    def _publish(self, snapshot: dict) -> None:
        version = int(snapshot["version"])
        frame = make_frame("params", version, snapshot)
        with self._lock:
            self._params, self._version = frame, version

    # ---- the command and its loop (one thread) ----

    def run(self, cfg_json: str, argv_json: str, run_training: str = RUN_TRAINING) -> str:
        """The train command's run (``run_training``: ``module:function``) with ``serve`` as the
        loop; JSON of eval.json's dict (or of the counters), or ``{"error": message}`` for a
        refusal or a stop (bad input, a damaged run folder, every actor gone)."""
        import importlib
        module, _, name = run_training.partition(":")
        run_fn = getattr(importlib.import_module(module), name)
        clock = time.time()  # wall time counts from here: demonstrations included
        try:
            cfg = settings.resolve(config_from_json(cfg_json))
            with runfolder.exclusive(cfg.resume or cfg.out):
                summary = run_fn(cfg, json.loads(argv_json), clock, learn=self.serve)
        except (loop.TrainingStopped, ValueError, OSError) as e:
            self.state = "failed"
            return json.dumps({"error": str(e)})
        except BaseException:
            self.state = "failed"
            raise
        self.state = "done"
        return json.dumps(summary)

    def _next_message(self, cfg, step: int) -> dict:
        """The next queued batch; waits, but raises TrainingStopped once ``stop`` was called."""
        while True:
            if self._abort is not None:
                raise loop.TrainingStopped(f"training stopped at step {step}: {self._abort}")
            try:
                return self._queue.get(timeout=0.2)
            except queue.Empty:
                continue

    def serve(self, run) -> None:
        """``loop.learn`` on the learner's side: batches from the queue until ``cfg.steps``.

        ``run.actor`` (built by ``wiring.build_run``) never steps here: it stands for all actors
        together in the counters and checkpoints (steps, episodes), so the run folder is the one
        of a one-process run, and ``--resume`` works either way.
        """
        from minihil.progress import Ticker
        cfg, learner, counters, total = run.cfg, run.learner, run.counters, run.actor
        ticker = Ticker("train", cfg.steps, "transitions", start=total.steps)
        next_row = (total.steps // cfg.log_every + 1) * cfg.log_every
        stats, synced_at = {}, learner.updates
        self._publish(run.snapshot)
        self._check = learner.check
        with self._lock:
            self.accepted = self.received = total.steps
            self.steps, self.state = cfg.steps, "serving"
            self.serving[0] = time.time()
        while total.steps < cfg.steps:
            message = self._next_message(cfg, total.steps)
            learner.ingest(message)  # routing: interventions to both buffers (Section 3.4)
            n, n_updates = len(message["action"]), 0
            total.steps += n
            total.episodes += len(message["episode/success"])
            self.received = total.steps
            counters["intervention_transitions"] += int(message["intervened"].sum())
            # ---------------- ALGO LOGIC: RLPD updates at the update-to-data ratio ----------------
            if learner.received >= cfg.learning_starts:
                n_updates = int(cfg.utd * learner.received) - int(cfg.utd * (learner.received - n))
                try:
                    stats = learner.update(n_updates) or stats
                except FloatingPointError as err:
                    loop.finish_curves(run)
                    raise loop.TrainingStopped(f"training stopped at step {total.steps}: {err} Continue from "
                                                f"the last good checkpoint with --resume {run.dir}") from err
            if total.steps - counters["last_sync"] >= cfg.sync_every:
                if learner.updates != synced_at:  # (no new snapshot while nothing was learnt)
                    run.snapshot = learner.snapshot()
                    self._publish(run.snapshot)  # learner -> actors: the only way weights travel
                    synced_at = learner.updates
                counters["last_sync"] = total.steps
            # ------------------------------------------------------------------------------------
            row_due, next_row = loop.record(run, message, stats, n_updates, n, total.steps, next_row)
            if total.steps >= counters["next_checkpoint"]:  # (no episode boundary: actors are mid-episode)
                run.log.write()
                counters["next_checkpoint"] = total.steps + cfg.checkpoint_every
                loop.checkpoint(run)
            heard = sum(time.time() - t < 10 for t in list(self.heard.values()))
            ticker.update(total.steps, loop.progress_text(total, learner, run.log, stats) +
                          f" | actors heard in 10 s {heard}", force=row_due)
        if counters.get("env_transitions") != total.steps or counters.get("episode_cut") is None:
            loop.checkpoint(run)
        with self._lock:
            self.state, self.serving[1] = "evaluating", time.time()


# ----------------------------------------------------------------------------------------------
# An actor's side (a Ray actor, one thread)

class ActorRole:
    """One env + ``minihil.actor.Actor``; ``run(learner)`` pulls snapshots and pushes batches
    until the learner says stop. Every ``ray.get`` has ``timeout``; an unanswered push is sent
    again (the learner counts it once) up to ``RESENDS`` times."""

    def __init__(self, cfg_json: str, index: int, timeout: float):
        self.cfg = cfg = config_from_json(cfg_json)
        self.index, self.id, self.timeout = int(index), f"actor-{int(index)}", float(timeout)
        self.env = wiring.make_env(cfg)
        self.keys = wiring.policy_keys(self.env.observation_space, cfg.obs)
        grasp = wiring.grasp_config(cfg, self.env)
        self.policy = wiring.make_agent(self.env, self.keys, cfg.obs, wiring.agent_config(cfg),
                                       np.random.default_rng(0), policy_only=True, grasp=grasp)  # weights: snapshots
        self.actor = None  # made in run, once the learner's welcome gives the streams' start
        self.counts = {"batches": 0, "taken": 0, "resent": 0, "busy": 0, "action_sum": 0.0}

    def _get(self, ref):
        import ray
        return ray.get(ref, timeout=self.timeout)

    def _pull_params(self, learner, ref=None) -> None:
        """Load the learner's newest snapshot (``ref``: a ``params`` call already made)."""
        ref = learner.params.remote() if ref is None else ref
        kind, version, _, message = receive(self._get(ref), ("params", "heartbeat"), "params")
        if kind == "params":
            self.actor.load_params(message)

    def _push(self, learner, frame: bytes, seq: int, ref=None) -> dict:
        """Send batch ``seq`` until the learner takes it (or says stop); the ack's message.
        ``ref``: the push already sent, whose answer comes first."""
        import ray
        unanswered = 0
        while True:
            try:
                ref = learner.push.remote(frame) if ref is None else ref
                data = self._get(ref)
                ref = None
            except ray.exceptions.GetTimeoutError:
                unanswered += 1
                if unanswered > RESENDS:
                    raise TimeoutError(f"{self.id}: the learner did not acknowledge batch {seq} in {unanswered} "
                                       f"tries of {self.timeout} s (--ray-timeout)") from None
                ref = None
                self.counts["resent"] += 1
                print(f"minihil.ray_roles: {self.id}: no ack for batch {seq} within {self.timeout} s; "
                      f"sending it again ({unanswered} of {RESENDS})", file=sys.stderr, flush=True)
                continue
            _, ack, _, message = receive(data, ("ack",), "ack")
            if ack != seq:
                raise FrameError(f"ack for batch {ack}, expected {seq}")
            if not bool(message["busy"]) or bool(message["stop"]):
                return message
            self.counts["busy"] += 1  # the learner's queue is full: the same batch again, shortly
            time.sleep(BUSY_WAIT_S)
            ref = None

    def run(self, learner) -> bytes:
        """Collect and push until the learner's budget is reached; a heartbeat frame with this
        actor's counts (``taken`` transitions acknowledged, ``action_sum`` over them)."""
        _, counted, _, welcome = receive(self._get(learner.hello.remote(make_frame("hello", 0, None, self.id))),
                                         ("welcome",), "welcome")
        from minihil.actor import Actor
        cfg, rngs = self.cfg, actor_rngs(self.cfg.seed, self.index, int(welcome["received"]))
        self.actor = Actor(self.env, wiring.make_human(cfg, rngs, self.env), self.policy,
                           wiring.make_featurize(cfg.obs, self.keys), self.keys, rngs, random_steps=cfg.random_steps)
        while self.actor.version < 0:  # no snapshot before the learner's demos are in
            self._pull_params(learner)
            if self.actor.version < 0:
                time.sleep(0.2)
        # One push in flight: the next batch is collected while the learner answers the last one
        # (and while a snapshot the ack announced comes), so the actor waits only for slow answers.
        seq, pending, params_ref, sender = counted, None, None, f"{self.id}@{int(welcome['session'])}"
        while True:
            message = self.actor.collect(self.cfg.send_every)
            if params_ref is not None:
                self._pull_params(learner, params_ref)
                params_ref = None
            if pending is not None:
                ack = self._push(learner, *pending[:3])
                taken = int(ack["taken"])
                self.counts["batches"] += 1
                self.counts["taken"] += taken
                self.counts["action_sum"] += float(np.asarray(pending[3][:taken], np.float64).sum())
                if bool(ack["stop"]):
                    break  # (the batch just collected is not sent: the budget is reached)
                if int(ack["params_version"]) > self.actor.version:
                    params_ref = learner.params.remote()
            seq += 1
            frame = make_frame("batch", seq, message, sender)
            pending = (frame, seq, learner.push.remote(frame), message["action"])
        return make_frame("heartbeat", self.counts["taken"], frame_entries(**self.counts, steps=self.actor.steps))

    def ping(self) -> bytes:
        return make_frame("heartbeat", 0 if self.actor is None else self.actor.steps)
