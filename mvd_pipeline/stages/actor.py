"""finetune's acting in its own process: the simulator steps while the learner updates.

The actor plays episodes with its own copy of the agent and sends each finished one to the parent,
which writes it to the dataset and the cache as before. Acting and learning go in lock-step, one
training phase apart (an asynchronous actor-learner with a lag of one phase):

    parent: allow(steps k+1, weights version v)  -> updates of phase k  -> publish(version v+1)
    actor:  plays steps k -> k+1 with weights v, reports ("steps", k+1), waits for the next allow

so the actor never runs more than `train_every` env steps ahead and the ratio of env steps to
updates is the recipe's. A phase's steps act with the weights from before the previous phase's
updates; in the serial loop they acted with the weights after them.

Weights travel through two shared-memory slots: version v lives in slot v % 2, and the parent writes
version v + 2 only after the actor has reported the steps it played with version v, so a slot is
never written while it is read. The actor runs at the lowest CPU priority with one torch thread
(signals.leave_cores_to_parent); while the learner waits for it, it has the cores to itself. It holds
nothing durable: on a stop the episode in progress is dropped, as in the serial loop.
"""

from __future__ import annotations

import signal
import traceback

import torch
import torch.multiprocessing as mp

from mvd_pipeline.data.episodes import EpisodeRecord
from mvd_pipeline.envs import make_env
from mvd_pipeline.models import agent_config_from_dict, build_agent
from mvd_pipeline.signals import die_with_parent, leave_cores_to_parent, leave_stops_to_parent, receive_from_helper
from mvd_pipeline.stages.agent_policy import AgentPolicy
from mvd_pipeline.stages.rollout import play_episode


class _Stop(Exception):
    pass


def _actor_main(task, env_settings, description, views, noise, seed, first_episode, env_steps, slots, inbox, outbox):
    die_with_parent(signal.SIGKILL)
    leave_stops_to_parent()
    leave_cores_to_parent()
    torch.set_num_threads(1)  # acting is one observation a step: more threads only add synchronisation
    try:
        env = make_env(task, **env_settings)
        config = agent_config_from_dict({**description["config"], "device": "cpu"})
        agent = build_agent(
            description["method"],
            description["num_views"],
            description["action_dim"],
            description["image_size"],
            config,
        ).eval()
        policy = AgentPolicy(agent, views, deterministic=False, exploration_noise=noise)
    except Exception as e:  # noqa: BLE001 - one line for the parent to raise
        outbox.put(("error", f"the actor could not start: {type(e).__name__}: {e}"))
        return
    outbox.put(("ready",))
    state = {"allowed": env_steps, "loaded": -1, "steps": env_steps}

    def wait_for_allow() -> None:
        message = inbox.get()
        if message[0] == "stop":
            raise _Stop
        _, state["allowed"], version = message
        if version != state["loaded"]:
            agent.load_state_dict(slots[version % 2])
            state["loaded"] = version

    def after_step() -> None:
        state["steps"] += 1
        if state["steps"] >= state["allowed"]:
            outbox.put(("steps", state["steps"]))
            wait_for_allow()

    try:
        wait_for_allow()
        episode = first_episode
        while True:
            torch.manual_seed(seed + episode)  # the actor's action noise, reproducible per episode
            record = play_episode(env, policy, seed=seed + episode, after_step=after_step)
            outbox.put(("episode", state["steps"], record))
            episode += 1
    except _Stop:
        pass
    except Exception as e:  # noqa: BLE001
        outbox.put(("error", f"the actor failed: {type(e).__name__}: {e}\n{traceback.format_exc(limit=3)}"))
    finally:
        env.close()


class ActorProcess:
    """`with ActorProcess(...) as actor:` then `allow`, `receive`, `publish` (see the module text)."""

    def __init__(
        self,
        task: str,
        env_settings: dict,
        agent,
        views: list[str],
        exploration_noise: float,
        seed: int,
        first_episode: int,
        env_steps: int,
    ):
        ctx = mp.get_context("spawn")  # no fork of a process that holds GL contexts
        weights = agent.state_dict()
        self._slots = [
            {k: v.detach().to("cpu", copy=True).share_memory_() for k, v in weights.items()} for _ in range(2)
        ]
        self.version = 0
        self._inbox, self._outbox = ctx.Queue(), ctx.Queue()
        self._process = ctx.Process(
            target=_actor_main,
            args=(
                task,
                env_settings,
                agent.describe(),
                list(views),
                exploration_noise,
                seed,
                first_episode,
                env_steps,
                self._slots,
                self._inbox,
                self._outbox,
            ),
            daemon=True,
            name="mvd-actor",
        )
        self._process.start()
        self.receive()  # "ready", or the child's error

    def allow(self, env_steps: int) -> None:
        """Let the actor play until `env_steps` with the newest published weights."""
        self._inbox.put(("allow", env_steps, self.version))

    @torch.no_grad()
    def publish(self, agent) -> None:
        """The learner's current weights become the next version."""
        self.version += 1
        slot = self._slots[self.version % 2]
        for name, value in agent.state_dict().items():
            slot[name].copy_(value)

    def receive(self) -> tuple[str, int] | tuple[str, int, EpisodeRecord] | tuple[str]:
        """The actor's next message: ("steps", n), ("episode", n, record) or ("ready",)."""
        return receive_from_helper(self._process, self._outbox, "the actor process died; rerun with --resume")

    def close(self) -> None:
        if self._process.is_alive():
            self._inbox.put(("stop",))
            self._process.join(timeout=5)
        if self._process.is_alive():
            self._process.kill()
            self._process.join()

    def __enter__(self) -> ActorProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
