"""``python -m minihil.train --ray auto|local|HOST:PORT --actors N ...``: a run on a Ray cluster.

    pip install -e '.[ray]'
    ray start --head                          # on the machine that keeps the run folder
    ray start --address HEAD_IP:6379          # on every other machine (each with minihil installed)
    python -m minihil.train --ray auto --actors 4 --task insert --obs state --steps 6000
    python -m minihil.train --ray local --actors 2 ...   # a Ray instance on this machine alone

(``python -m minihil.ray_cluster`` is the same command: ``train`` hands a command line with
``--ray`` to ``main`` here.) This is the driver: it joins the cluster (``connect``), starts the
learner on its own node (it writes the run folder there: the one-process run's files, so the
plots, ``load_policy`` and ``--resume`` work on it, in one process or on Ray again) and
``--actors`` actors on any node (``minihil.ray_roles``), and watches them (``Driver``): every
``ray.get`` has a timeout (``--ray-timeout``); an actor that dies is reported, restarted by Ray
up to ``--ray-restarts`` times, and the learner goes on with the others; the run stops with a
message when every actor is gone; a learner that dies ends the run, its last checkpoint in the
run folder (``--resume``).
"""
import argparse
import json
import os
import socket
import sys
import threading
import time

from minihil import cli, loop, settings
from minihil.ray_roles import (CPUS_PER_ROLE, EXTRA, ActorRole, LearnerRole, config_to_json, import_ray,
                               last_line, receive)


def check_ray_address(address: str) -> str:
    """``auto``, ``local`` or ``HOST:PORT`` (a Ray head's GCS port, 6379 by default); for
    HOST:PORT, something must listen there (``ray.init`` itself would wait for minutes)."""
    if address in ("auto", "local"):
        return address
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--ray {address!r}: expected auto (the cluster this machine joined with ray "
                         f"start), local (a Ray instance for this command alone) or HOST:PORT of a Ray "
                         f"head (e.g. 10.0.0.5:6379)")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=5.0).close()
    except OSError as e:
        raise ValueError(f"--ray {address}: cannot reach a Ray head there ({type(e).__name__}: {e}); "
                         f"start one with 'ray start --head' on that machine, or give --ray auto") from None
    return address


def connect(address: str, cpus: int = 1, exit_after=None):
    """``ray.init`` for ``--ray``: joins a cluster (``auto``, ``HOST:PORT``), or starts a local
    instance (``local``, with at least ``cpus`` logical CPUs: one per role, which Ray counts, not
    measures); nothing when Ray is already initialised (tests start their own). In the
    main thread: Ray ties the processes it starts to the life of the thread that started them.

    ``exit_after`` (commands only): seconds after which a ``ray.init`` that has not returned (a
    HOST:PORT where something other than Ray listens: Ray retries for minutes) ends the process
    with exit code 1 and a message; nothing has been written by then."""
    ray = import_ray()
    if ray.is_initialized():
        return ray
    check_ray_address(address)
    kwargs = ({"address": "local", "include_dashboard": False, "num_cpus": max(os.cpu_count() or 1, cpus)} if address == "local"
              else {"address": address})
    advice = "start one with 'ray start --head', or give --ray local for a Ray instance on this machine"

    def give_up():
        print(f"minihil.train --ray: --ray {address}: no Ray cluster answered within {exit_after:g} s "
              f"(--ray-timeout); {advice}", file=sys.stderr, flush=True)
        os._exit(1)
    watchdog = threading.Timer(exit_after, give_up) if exit_after else None
    if watchdog is not None:
        watchdog.daemon = True
        watchdog.start()
    try:
        ray.init(**kwargs)
    except (ConnectionError, ValueError, RuntimeError) as e:
        raise ValueError(f"--ray {address}: cannot join a Ray cluster ({type(e).__name__}: {e}); {advice}") from None
    finally:
        if watchdog is not None:
            watchdog.cancel()
    return ray


def learner_options(ray, actors: int) -> dict:
    """The learner on this node (it writes the run folder here), with a thread per actor."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy
    here = ray.get_runtime_context().get_node_id()
    return {"num_cpus": CPUS_PER_ROLE, "max_concurrency": actors + 4, "max_restarts": 0,
            "scheduling_strategy": NodeAffinitySchedulingStrategy(here, soft=False)}


class Driver:
    """Starts the learner and ``n`` actors, restarts or drops actors that die, and waits for the
    learner's ``run`` (all with timeouts); ``events`` lists what happened, for the report."""

    def __init__(self, ray, cfg, argv, n_actors: int, timeout: float, restarts: int, log=print):
        self.ray, self.cfg, self.n, self.timeout, self.restarts = ray, cfg, n_actors, timeout, restarts
        self.log, self.events = log, []
        cfg_json = config_to_json(cfg)
        self.learner = ray.remote(LearnerRole).options(**learner_options(ray, n_actors)).remote()
        self.run_ref = self.learner.run.remote(cfg_json, json.dumps(list(argv)))
        remote_actor = ray.remote(ActorRole).options(num_cpus=CPUS_PER_ROLE, max_restarts=restarts,
                                                     max_task_retries=0)
        self.actors = [remote_actor.remote(cfg_json, i, timeout) for i in range(n_actors)]
        self.started = [False] * n_actors
        self.deaths = [0] * n_actors
        self.refs = {}         # run ref -> actor index
        self.results = {}      # actor index -> its final heartbeat message
        self.last_kill = [0.0] * n_actors
        self.started_at = [0.0] * n_actors
        self.unplaced = set()  # actors reported as not running yet
        self.pings = {}        # actor index -> a ping sent after its death (its run starts on the answer)
        self.stopping = False  # the learner was told to stop (no actor left)

    def status(self) -> tuple:
        """``(transitions received, the status frame's message)``; TrainingStopped if the learner
        died; ``(None, None)`` (reported) if it did not answer within ``timeout``."""
        try:
            data = self.ray.get(self.learner.status.remote(), timeout=self.timeout)
        except self.ray.exceptions.GetTimeoutError:
            self.event(f"the learner did not answer a status call within {self.timeout:g} s (--ray-timeout)")
            return None, None
        except self.ray.exceptions.RayActorError as e:
            raise self.learner_died(e) from None
        _, received, _, message = receive(data, ("heartbeat",), "status")
        return received, message

    def learner_died(self, e) -> Exception:
        return loop.TrainingStopped(f"the learner died ({last_line(e)}); its last "
                                     f"checkpoint is in {self.cfg.resume or self.cfg.out}: continue with --resume")

    def event(self, text: str) -> None:
        self.events.append(text)
        self.log(f"minihil.ray_cluster: {text}", file=sys.stderr, flush=True)

    def start_actor(self, i: int) -> None:
        self.refs[self.actors[i].run.remote(self.learner)] = i
        self.started[i], self.started_at[i] = True, time.time()

    def actor_ended(self, ref) -> None:
        """An actor's ``run`` returned: its counts, or a death to report (its run is started
        again once Ray has restarted it and it answers a ping: ``revive``)."""
        exc = self.ray.exceptions
        i = self.refs.pop(ref)
        try:
            _, taken, _, message = receive(self.ray.get(ref, timeout=self.timeout), ("heartbeat",), "actor result")
            self.results[i] = {k: v.item() for k, v in message.items()}
            return
        except exc.ActorDiedError as e:  # for good: killed without restart, or Ray's restarts used up
            self.event(f"actor-{i}: gone ({last_line(e)}); {self.left()}")
            return
        except exc.RayActorError as e:  # its process died; Ray restarts it (ActorUnavailableError)
            self.deaths[i] += 1
            why = f"its process died ({last_line(e)}); Ray restarts it ({self.deaths[i]} of --ray-restarts {self.restarts})"
        except Exception as e:  # an error raised inside its run (no ack in time, a refused frame)
            self.deaths[i] += 1
            if self.deaths[i] > self.restarts:
                self.event(f"actor-{i}: stopped ({type(e).__name__}: {last_line(e)}) more than --ray-restarts "
                           f"{self.restarts} times; {self.left()}")
                return
            why = f"stopped ({type(e).__name__}: {last_line(e)}); starting it again"
        self.event(f"actor-{i}: {why}; the learner goes on")
        self.pings[i] = self.actors[i].ping.remote()

    def left(self) -> str:
        n = len(self.refs) + len(self.pings)
        return f"the learner goes on with {n} actor(s)" if n else "no actor is left"

    def revive(self) -> None:
        """Start the run of each actor that answers its ping again; ping again one still restarting
        (calls fail while Ray restarts an actor); drop one gone for good."""
        exc = self.ray.exceptions
        for i, ref in list(self.pings.items()):
            ready, _ = self.ray.wait([ref], timeout=0)
            if not ready:
                continue
            del self.pings[i]
            try:
                self.ray.get(ref, timeout=self.timeout)
            except exc.ActorDiedError as e:
                self.event(f"actor-{i}: gone ({last_line(e)}); {self.left()}")
                continue
            except exc.RayActorError:
                self.pings[i] = self.actors[i].ping.remote()  # still restarting
                continue
            self.start_actor(i)

    def check_actors(self, message) -> None:
        """Report an actor not running ``timeout`` s after its start (no node had a CPU for it);
        kill one that said hello but has sent nothing for ``timeout`` s (Ray restarts it)."""
        heard = {str(a) for a in message["actors"]}
        for i in set(self.refs.values()) - self.unplaced:
            if f"actor-{i}" not in heard and time.time() - self.started_at[i] > self.timeout:
                self.unplaced.add(i)
                self.event(f"actor-{i}: not running {self.timeout:g} s after its start; each actor needs "
                           f"{CPUS_PER_ROLE} free CPU on a node of the cluster (see ray status)")
        for actor, silent in zip(message["actors"], message["actors/silent_s"]):
            name, _, i = str(actor).rpartition("-")
            if name != "actor" or not i.isdigit() or int(i) >= self.n:
                continue
            i = int(i)
            if silent > self.timeout and i in self.refs.values() and time.time() - self.last_kill[i] > self.timeout:
                self.last_kill[i] = time.time()
                self.event(f"{actor}: silent for {silent:.0f} s (--ray-timeout {self.timeout:g}); killing it")
                self.ray.kill(self.actors[i], no_restart=False)

    def wait(self) -> dict:
        """Until the learner's ``run`` returns: its summary (eval.json's dict or the counters)."""
        ray = self.ray
        while True:
            # short slices until every actor's run is started (they start once the learner serves)
            ready, _ = ray.wait([self.run_ref] + list(self.refs), num_returns=1,
                                timeout=1.0 if all(self.started) else 0.1)
            if self.run_ref in ready:
                break
            for ref in ready:
                self.actor_ended(ref)
            self.revive()
            received, message = self.status()
            if message is not None and str(message["state"]) == "serving":
                for i in range(self.n):
                    if not self.started[i]:
                        self.start_actor(i)
                if not self.refs and not self.pings and not self.stopping and int(message["accepted"]) < int(message["steps"]):
                    self.stopping = True
                    self.learner.stop.remote("every actor is gone (the messages above say how)")
                self.check_actors(message)
        try:
            result = json.loads(ray.get(self.run_ref, timeout=self.timeout))
        except ray.exceptions.RayActorError as e:
            raise self.learner_died(e) from None
        # the actors stop at the budget's ack; give them a moment (close() kills the others)
        ready, _ = ray.wait(list(self.refs), num_returns=len(self.refs), timeout=min(self.timeout, 5.0))
        for ref in ready:
            self.actor_ended(ref)
        if "error" in result:
            raise loop.TrainingStopped(result["error"])
        return result

    def close(self) -> None:
        for handle in self.actors:
            self.ray.kill(handle, no_restart=True)
        self.ray.kill(self.learner, no_restart=True)


def train_on_ray(cfg, argv, address: str, n_actors: int, timeout: float = 60.0, restarts: int = 3,
                 exit_after=None) -> dict:
    """One training run with the learner and ``n_actors`` actors on Ray; eval.json's dict
    (``exit_after``: see ``connect``)."""
    if cfg.human in settings.PEOPLE:
        raise ValueError(f"--human {cfg.human}: a person drives the robot in the MuJoCo viewer of their own "
                         f"machine; run it with the one-process loop (without --ray)")
    if cfg.algo != "rlpd":
        raise ValueError(f"--algo {cfg.algo} learns from the demos alone, with no actors; run it without --ray")
    cfg = settings.resolve(cfg)  # bad settings are refused before Ray starts
    ray = connect(address, cpus=n_actors + 1, exit_after=exit_after)
    driver = Driver(ray, cfg, argv, n_actors, timeout, restarts)
    try:
        return driver.wait()
    finally:
        driver.close()


# ----------------------------------------------------------------------------------------------
# Command line: the train flags, plus these

def ray_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m minihil.train", add_help=False)
    p.add_argument("--ray", required=True, metavar="auto|local|HOST:PORT",
                   help="run on Ray: auto (the cluster this machine joined with ray start), local (a Ray "
                        "instance for this command) or HOST:PORT of a Ray head; needs " + EXTRA)
    p.add_argument("--actors", type=cli.ranged(int, 1, 1024), default=2,
                   help="actors (each an env and a policy copy) as Ray actors, on any node (default 2)")
    p.add_argument("--ray-timeout", type=cli.ranged(float, 1, 3600), default=60.0,
                   help="seconds every ray.get waits; an actor silent this long is killed and restarted (default 60)")
    p.add_argument("--ray-restarts", type=cli.ranged(int, 0, 1000), default=3,
                   help="times Ray restarts an actor that dies before the run goes on without it (default 3)")
    return p


def parse(argv) -> tuple:
    """``(ray options, TrainConfig, the settings given)`` from a ``--ray`` command line."""
    if any(a in ("-h", "--help") for a in argv):
        ray_parser().print_help()
        print("\nand every flag of python -m minihil.train:\n")
        settings.build_parser().print_help()
        sys.exit(0)
    opts, rest = ray_parser().parse_known_args(argv)
    cfg, given = settings.parse_args(rest)
    return opts, cfg, given


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    opts, cfg, given = parse(argv)

    def body():
        if not cfg.resume:
            settings.check_flags_apply(cfg, given)
        c = settings.config_for_resume(cfg.resume, cfg, given) if cfg.resume else cfg
        train_on_ray(c, argv, opts.ray, opts.actors, opts.ray_timeout, opts.ray_restarts, exit_after=opts.ray_timeout)
    return cli.run_command("minihil.train --ray", body, errors=(loop.TrainingStopped, ValueError, ImportError))


if __name__ == "__main__":
    sys.exit(main())
