"""The learner and the actor as processes of their own (HIL-SERL Section 3.2, Fig. 2).

    python -m minihil.learner --listen 127.0.0.1:5555 --run runs/x --task insert --obs state
    python -m minihil.actor --learner 127.0.0.1:5555              # as many as you like, any order

The learner owns the run folder, the buffers and the agent; it takes the actors' TransitionBatches
over ``minihil.transport``, runs RLPD updates and publishes ParamSnapshots. An actor owns an env, a
human and a copy of the policy; it gets the run's settings from the learner's welcome, so it needs
only the learner's address. Either may start first: an actor waits (retrying with backoff) until
the learner listens. ``python -m minihil.train --processes`` starts and watches both kinds
(``minihil.processes``).

Speed (issue 11 item 6): actor and learner work at the same time. The actor sends a batch and goes
on collecting; it waits only when ``--actor-lead`` transitions of its own are not yet taken in
by the learner. The learner takes a batch in (and acknowledges it) only once it has made the
updates that ``--utd`` allows for the transitions before it: ``--utd`` is a cap, at most ``utd``
updates per received transition (after ``learning_starts``). With a short lead the run keeps
``utd`` updates per transition, as the one-process loop does, and the actor's env steps overlap
the learner's updates; with a long lead the actors run ahead and the learner falls behind
(``learner.csv``'s ``updates_per_transition`` says how far). (The paper's learner just runs.)

Faults: every receive has a timeout (``transport``); an actor keeps each batch until the learner's
checkpoint holds it (``keep_until_saved``), so a learner killed and restarted from its checkpoint
(buffers included) gets again what it lost, and counts each batch once (the checkpoint holds the
last batch of each actor in its buffers, ``state.json``'s ``transport``). An actor that loses its
learner stops collecting once its lead is used up, keeps what it has, and reconnects with backoff.
"""
import argparse
import dataclasses
import ipaddress
import json
import os
import queue
import socket
import sys
import time
import zlib

import numpy as np

from minihil import cli, runfolder, transport, wiring
from minihil.actor import Actor, truncate_batch
from minihil.loop import TrainingStopped, checkpoint, finish_curves, progress_text
from minihil.runner import run_training
from minihil.settings import TrainConfig, build_parser, config_for_resume, resolve
from minihil.viewer import VIEWER_GONE_EXIT, ViewerGone

DEFAULT_PORT = 5555
ACTOR_BACKOFF = (0.05, 0.5)  # an actor's first and largest delay between connection attempts, s


def parse_address(text: str, flag: str) -> tuple:
    """``"HOST:PORT"`` -> ``(host, port)``; ValueError naming ``flag`` otherwise (an IPv6 address
    too: ``transport`` speaks IPv4 only, see ``channel.check_address``)."""
    text = str(text)
    host, sep, port = text.rpartition(":")
    example = f"e.g. 127.0.0.1:{DEFAULT_PORT}"
    if not sep or not host or not (port.isascii() and port.isdigit()) or not 0 <= int(port) <= 65535:
        raise ValueError(f"{flag} {text[:100]!r}: expected HOST:PORT with a port in 0..65535, {example}")
    if ":" in host or host.startswith("["):
        try:
            ipaddress.IPv6Address(host.strip("[]").partition("%")[0])
        except ValueError:
            raise ValueError(f"{flag} {text[:100]!r}: expected HOST:PORT (one colon, before the port), "
                             f"{example}") from None
        transport.check_address((host.strip("[]"), int(port)), None, flag)  # (refuses it, saying why)
    return host, int(port)


def check_port_free(address) -> None:
    """Refuse, before any work, an address where another process listens (or that is not ours)."""
    try:
        with socket.socket(socket.AF_INET) as s:  # (IPv4 only, as multiprocessing.connection's Listener)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the Listener does
            s.bind(address)
    except OSError as e:
        raise ValueError(f"--listen {address[0]}:{address[1]}: cannot listen there ({e.strerror or e}); "
                         f"another learner running? choose another port") from None
    except (ValueError, UnicodeError) as e:  # a NUL byte, a name IDNA cannot encode
        raise ValueError(f"--listen {address[0][:100]!r}:{address[1]}: not a host name ({e})") from None


def allowed_updates(utd: float, received: int, learning_starts: int) -> int:
    """--utd as a cap: the most updates the learner may have made after ``received`` transitions."""
    return int(utd * (received - learning_starts)) if received >= learning_starts else 0


# ----------------------------------------------------------------------------------------------
# The learner

class ActorTally:
    """What the learner's checkpoint records of its actors, who live in other processes: the
    transitions and episodes received, the snapshot last published (stands in for ``Actor``)."""
    at_episode_boundary = True  # (each actor's episodes are its own business)

    def __init__(self):
        self.steps, self.episodes, self.version = 0, 0, -1

    def load_params(self, snapshot: dict) -> None:
        self.version = int(snapshot["version"])

    def state_dict(self) -> dict:
        return {"steps": np.array(self.steps), "episodes": np.array(self.episodes)}

    def load_state_dict(self, state: dict) -> None:
        self.steps, self.episodes = int(state["steps"]), int(state["episodes"])


def saved_transport(run) -> dict:
    """The checkpoint's ``transport`` entry checked: ``{actor id: last batch in the buffers}``."""
    state = run.transport or {}
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, int) and v >= 0
                                              for k, v in state.items()):
        raise ValueError(f"{run.dir}: the checkpoint's 'transport' entry is damaged: {str(state)[:100]}")
    return dict(state)


def build_learner_run(cfg: TrainConfig, clock: float):
    """``wiring.build_run`` for the learner process: the same parts, but its actors are elsewhere,
    so ``run.actor`` is an ``ActorTally`` (built without a human: no viewer opens here)."""
    run = wiring.build_run(dataclasses.replace(cfg, human="none"), clock)
    run.cfg, run.actor = cfg, ActorTally()
    return run


def serve(run, address, authkey, heartbeat: float = 0.5, timeout: float = 5.0) -> None:
    """The learner's loop, until ``cfg.steps`` transitions: take batches from any number of actors,
    update at most ``utd`` times per transition, publish snapshots, checkpoint (then tell the
    actors what is saved). Called by ``runner.run_training`` in place of ``loop.learn``."""
    from minihil.progress import Ticker
    cfg, learner, counters = run.cfg, run.learner, run.counters
    tally = run.actor
    ingested = saved_transport(run)  # actor id -> last batch in the buffers
    run.transport = ingested
    inbox = queue.SimpleQueue()      # (actor id, seq, message), from the server's threads
    ids = sorted(ingested)
    state = {"transport/actor": np.array(ids, dtype=str).reshape(len(ids)),
             "transport/last_seq": np.array([ingested[i] for i in ids], np.int64)}
    welcome = {"config": np.array(json.dumps(dataclasses.asdict(cfg)))}

    def take(actor, seq, message):  # (in a server thread) a ValueError refuses the batch, and its sender
        learner.check(message)
        inbox.put((actor, seq, message))
    server = transport.Server(take, address, authkey,
                              heartbeat=heartbeat, timeout=timeout, state=state, welcome=welcome, durable=True,
                              manual_ack=True)
    print(f"learner: listening on {server.address[0]}:{server.address[1]} for actors "
          f"(python -m minihil.actor --learner {server.address[0]}:{server.address[1]})", flush=True)
    server.publish(run.snapshot)
    ticker = Ticker("train", cfg.steps, "transitions", start=learner.received)
    next_row = (learner.received // cfg.log_every + 1) * cfg.log_every
    last_sync, synced_updates, stats = learner.received, learner.updates, {}
    try:
        while learner.received < cfg.steps:
            owed = allowed_updates(cfg.utd, learner.received, cfg.learning_starts) - learner.updates
            try:  # a batch only once the updates owed for the earlier ones are made (--utd)
                item = inbox.get(timeout=0.1) if owed <= 0 else None
            except queue.Empty:
                item = None
            if item is not None:
                actor_id, seq, message = item
                message = truncate_batch(message, cfg.steps - learner.received)  # the budget, exactly
                learner.ingest(message)  # routing: interventions to both buffers (Section 3.4)
                counters["intervention_transitions"] += int(message["intervened"].sum())
                tally.steps, ingested[actor_id] = learner.received, seq
                for success, length, itv in zip(message["episode/success"], message["episode/length"],
                                                message["episode/intervened_steps"]):
                    tally.episodes += 1
                    run.log.add(learner.received, bool(success), int(length), int(itv))
                run.learner_log.add({}, 0, len(message["action"]))
                server.ack(actor_id, seq)  # its actor may collect more (TrainConfig.actor_lead)
            owed = allowed_updates(cfg.utd, learner.received, cfg.learning_starts) - learner.updates
            if owed > 0:
                # ---------------- ALGO LOGIC: one RLPD update, at most utd per transition ----------------
                try:
                    stats = learner.update(1) or stats
                except FloatingPointError as err:  # rlpd.NonFiniteLossError is one
                    finish_curves(run)
                    raise TrainingStopped(
                        f"training stopped at step {learner.received}: {err} Continue from the last good "
                        f"checkpoint (step {counters['env_transitions']}) with --resume {run.dir}, or try "
                        f"lower learning rates or another seed") from err
                run.learner_log.add(stats, 1, 0)
            if learner.received - last_sync >= cfg.sync_every and learner.updates > synced_updates:
                run.snapshot = learner.snapshot()
                tally.load_params(run.snapshot)
                server.publish(run.snapshot)  # learner -> actors: the only way weights travel
                last_sync, synced_updates = learner.received, learner.updates
                # ------------------------------------------------------------------------------------
            row_due = learner.received >= next_row or learner.received >= cfg.steps
            if row_due:
                run.learner_log.row(learner.received, learner.updates)
                next_row = (learner.received // cfg.log_every + 1) * cfg.log_every
            if learner.received >= counters["next_checkpoint"]:
                run.log.write()
                counters["next_checkpoint"] = learner.received + cfg.checkpoint_every
                checkpoint(run)
                server.mark_saved(ingested)  # the actors may now forget these batches
            ticker.update(learner.received, progress_text(tally, learner, run.log, stats) +
                          f" | actors {len(server.connected)}", force=row_due)
        if counters.get("env_transitions") != learner.received:
            checkpoint(run)
        server.mark_saved(ingested)
        server.stop()        # every actor gets a stop frame, and hangs up
        deadline = time.monotonic() + 2 * heartbeat
        while server.connected and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        server.close()


OWN_FLAGS = ("listen", "run", "authkey_file")  # the learner's own; every other flag is a TrainConfig setting


def learner_parser(suppress_defaults: bool = False) -> argparse.ArgumentParser:
    """``python -m minihil.train``'s parser (every TrainConfig setting) plus the learner's flags."""
    parser = build_parser(suppress_defaults)
    parser.prog = "python -m minihil.learner"
    parser.description = ("HIL-SERL's learner process (Section 3.2): serves actors (python -m minihil.actor) over "
                          "minihil.transport. A --run folder that holds a run is continued from its checkpoint (then "
                          "only --steps, --eval-trials, --log-every, --checkpoint-every and --gif may be given).")
    keep = {} if not suppress_defaults else {"default": argparse.SUPPRESS}
    parser.add_argument("--listen", help=f"HOST:PORT to listen on (default: 127.0.0.1:{DEFAULT_PORT})",
                        **(keep or {"default": f"127.0.0.1:{DEFAULT_PORT}"}))
    parser.add_argument("--run", required=True, help="the run folder (a new one, or one to continue)")
    parser.add_argument("--authkey-file", help=f"a file (chmod 600) holding the shared key; else "
                        f"${transport.AUTHKEY_ENV}; needed for a non-loopback address", **keep)
    return parser


def learner_main(argv=None) -> int:
    """``python -m minihil.learner``: the learner role (see the module docstring)."""
    values = vars(learner_parser().parse_args(argv))
    given = set(vars(learner_parser(suppress_defaults=True).parse_args(argv))) - set(OWN_FLAGS)
    own = argparse.Namespace(**{k: values.pop(k) for k in OWN_FLAGS})
    rest = [a for a in (sys.argv[1:] if argv is None else argv)]  # (config.json's command line)

    def body():
        address = parse_address(own.listen, "--listen")
        authkey = transport.load_authkey(own.authkey_file)
        transport.check_address(address, authkey, "--listen")
        cfg = TrainConfig(**values)
        if given & {"out", "resume"}:
            raise ValueError("give the run folder with --run DIR, not --out or --resume")
        if os.path.isfile(os.path.join(own.run, runfolder.CONFIG)) and not cfg.overwrite:
            cfg = config_for_resume(own.run, cfg, given)  # a restart: continue from the checkpoint
        else:
            from minihil.settings import check_flags_apply  # (grasp flags where they mean nothing, as train's)
            check_flags_apply(cfg, given)
            cfg = dataclasses.replace(cfg, out=own.run)
        clock = time.time()
        cfg = dataclasses.replace(resolve(cfg), processes=True)
        if cfg.algo != "rlpd":
            raise ValueError(f"--algo {cfg.algo} learns from the demos alone; it has no actors to serve")
        check_port_free(address)

        with runfolder.exclusive(own.run):
            run_training(cfg, rest, clock, learn=lambda run: serve(run, address, authkey), prog="minihil.learner",
                         build=build_learner_run)
    try:
        return cli.run_command("minihil.learner", body, errors=(TrainingStopped, ValueError))
    except KeyboardInterrupt:
        print("minihil.learner: interrupted; the run folder keeps its last checkpoint", file=sys.stderr, flush=True)
        return 130


# ----------------------------------------------------------------------------------------------
# The actor

def actor_rngs(seed: int, index: int, life: int) -> dict:
    """Actor ``index``'s random streams in its ``life``-th process (0, then 1 after a restart, ...):
    from the run's seed, apart from every other actor's and from the learner's."""
    children = np.random.SeedSequence(seed, spawn_key=(1 + index, life)).spawn(len(wiring.STREAMS))
    return {name: np.random.default_rng(child) for name, child in zip(wiring.STREAMS, children)}


def config_from_welcome(welcome: dict, where: str) -> TrainConfig:
    """The run's settings as the learner sent them; ValueError when this actor cannot use them."""
    try:
        settings = json.loads(str(welcome["config"]))
        cfg = TrainConfig(**settings)
        cli.check(cfg)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"the learner at {where} sent settings this actor cannot use ({type(e).__name__}: "
                         f"{str(e)[:300]}); "
                         f"are both the same version of minihil?") from None
    return cfg


def make_actor(cfg: TrainConfig, rngs: dict) -> Actor:
    """An actor's parts, as ``wiring.build_run`` makes them for the one-process loop."""
    env = wiring.make_env(cfg)
    keys = wiring.policy_keys(env.observation_space, cfg.obs)
    featurize = wiring.make_featurize(cfg.obs, keys)
    policy = wiring.make_agent(env, keys, cfg.obs, wiring.agent_config(cfg), np.random.default_rng(0),
                               policy_only=True, grasp=wiring.grasp_config(cfg, env))
    return Actor(env, wiring.make_human(cfg, rngs, env), policy, featurize, keys, rngs,
                 random_steps=cfg.random_steps)


def run_actor(address, actor_id: str, authkey=None, index=None, life: int = 0, log=print) -> int:
    """Feed the learner at ``address`` until it ends the run; returns the transitions sent.
    ``transport.RefusedByLearner`` when the learner refused its key or one of its batches."""
    where = f"{address[0]}:{address[1]}"
    index = zlib.crc32(actor_id.encode()) if index is None else index
    # a short largest backoff: a learner that starts or restarts (about a second) is found at once
    client = transport.ActorClient(address, actor_id, authkey, keep_until_saved=True, backoff=ACTOR_BACKOFF).start()
    try:
        log(f"{actor_id}: waiting for the learner at {where}")
        while client.welcome is None or client.params is None:  # the settings, then the first snapshot
            if client.stopped:
                return 0
            if client.refused:
                raise transport.RefusedByLearner(f"{client.refused}; give both the same key (--authkey-file or "
                                                 f"${transport.AUTHKEY_ENV})" if not client.batch_refused else
                                                 client.refused)
            time.sleep(0.05)
        cfg = config_from_welcome(client.welcome, where)
        actor = make_actor(cfg, actor_rngs(cfg.seed, index, life))
        lead = max(1, -(-cfg.actor_lead // cfg.send_every))  # in batches (a batch: <= send_every transitions)
        log(f"{actor_id}: acting in {cfg.task} ({cfg.obs}) for the learner at {where}")
        waiting = False
        while not client.stopped:
            if client.batch_refused:  # (the learner said why; the same actor would send the same again)
                raise transport.RefusedByLearner(f"{client.refused}; this actor stops")
            params = client.take_params()
            if params is not None:
                actor.load_params(params)  # the newest snapshot; the actor never waits for one
            if client.unacked >= lead:  # the learner is busy (or away): keep what we have, wait
                if not waiting and not client.connected:
                    log(f"{actor_id}: {client.unacked} batches wait for the learner; pausing until it is back")
                waiting = not client.connected
                time.sleep(0.002)
                continue
            waiting = False
            client.send(actor.collect(cfg.send_every))
        # (nothing to flush: the learner sends its last "saved" before "stop", and what is still
        # in the outbox lies beyond the budget, which the learner will never take)
        log(f"{actor_id}: the learner ended the run; {actor.steps} transitions, {actor.episodes} episodes")
        actor.env.close()
        return actor.steps
    finally:
        client.close()


def actor_main(argv=None) -> int:
    """``python -m minihil.actor``: the actor role (see the module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m minihil.actor",
                                     description="HIL-SERL's actor process (Section 3.2): runs the robot for a "
                                     "learner (python -m minihil.learner); the run's settings come from the learner.")
    parser.add_argument("--learner", default=f"127.0.0.1:{DEFAULT_PORT}", help="HOST:PORT of the learner (default: %(default)s)")
    parser.add_argument("--id", default=f"{socket.gethostname()}-{os.getpid()}",
                        help="this actor's name among the learner's actors (default: host-pid)")
    parser.add_argument("--index", type=cli.ranged(int, 0, 2**31), default=None,
                        help="which random streams to draw (default: from the id)")
    parser.add_argument("--life", type=cli.ranged(int, 0, 2**31), default=0,
                        help="how many times this actor was restarted (new random streams each time)")
    parser.add_argument("--authkey-file", help=f"a file (chmod 600) holding the shared key; else ${transport.AUTHKEY_ENV}")
    args = parser.parse_args(argv)

    def body():
        address = parse_address(args.learner, "--learner")
        authkey = transport.load_authkey(args.authkey_file)
        transport.check_address(address, authkey, "--learner")
        try:
            run_actor(address, args.id, authkey, args.index, args.life, log=lambda text: print(text, flush=True))
        except transport.RefusedByLearner:
            ended.append(transport.REFUSED_EXIT)
            raise
        except ViewerGone:  # the person closed the viewer: a restarted actor would open another one
            ended.append(VIEWER_GONE_EXIT)
            raise
    ended = []
    try:
        code = cli.run_command("minihil.actor", body, errors=(ValueError, ViewerGone))
        return ended[0] if ended else code
    except KeyboardInterrupt:
        print(f"minihil.actor: interrupted ({args.id})", file=sys.stderr, flush=True)
        return 130
