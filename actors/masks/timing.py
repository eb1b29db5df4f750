"""When an actor's envs ask the detector for masks, and when they wait (``actors.mask_sync``).

Every step, first each env with nothing in flight sends its newest frame, all of them in
one query before anyone waits, so the requests of one actor's envs reach the service
together and share a batch (and one Zenoh round trip). Then:

* ``latest`` never waits: the policy acts on the newest mask that has arrived;
* ``block`` waits for every env's mask of this very frame (the paper's synchronous
  loop, made as fast as it can be: one batch per actor per step, not one per env);
* ``bounded`` waits only for an env whose newest mask is older than
  ``actors.max_mask_age`` steps (the stale-synchronous middle ground of parameter
  servers). If the reply it waited for is itself too old (its request went out more than
  ``max_mask_age`` steps ago), it asks for this frame and waits for that too, so no
  step is ever taken on a mask older than the bound (unless the detector fails to answer:
  then it goes on with the mask it has, as every mode does, and the timeout is counted).

With ``actors.first_frame = "wait"`` (and any mode but ``block``, which waits anyway) an
episode's first frame is sent when it starts, and the env sits out (``acting``) until that
mask is in: the actor's other envs go on, and the actor waits only when none of its envs
can act. So an episode's first action never sees an empty mask, and the cores do not idle
while a reset waits for the detector (8.7% of the machine's time, at 2 actors of 4 envs, when
the whole actor waited: benchmarks/system/first_frame_idle.py).

A frame is never sent twice (at an episode's first step its frame was already sent).
Frames sent are handed to the tracker when there is one: a reply's box belongs to the
frame it was sent with.
"""

from __future__ import annotations

from typing import Any

from protocol.metric_names import Actor as A


class MaskTiming:
    def __init__(self, masks: Any, sync: str, max_age: int, tracking: Any = None,
                 first_frame_wait: bool = False) -> None:
        self.masks = masks
        self.sync = sync
        self.max_age = max_age
        self.tracking = tracking
        self.first_frame_wait = first_frame_wait and sync != "block"
        self.sent_step = [-1] * len(masks.envs)  # the step whose frame each env sent last, this episode
        self.waits = 0

    def new_episode(self, env_id: int) -> None:
        self.masks.envs[env_id].new_episode()
        self.sent_step[env_id] = -1
        if self.tracking is not None:
            self.tracking.new_episode(env_id)

    def start_episode(self, env_id: int, env: Any, obs: dict, info: dict, episode: int) -> None:
        """A new episode: with ``first_frame_wait``, its first frame goes out now and the env
        sits out of ``acting`` until that frame's mask (or a refusal) is in."""
        self.new_episode(env_id)
        if self.first_frame_wait:
            self.ask(env_id, env, obs, info, episode, 0)

    def awaiting_first(self, trackers: list[Any]) -> list[int]:
        """The envs whose episode's first mask is still in flight (at step 0 the only request
        an env can have in flight is its first frame's: ``exchange`` never sends a frame twice)."""
        if not self.first_frame_wait:
            return []
        return [i for i, state in enumerate(self.masks.envs) if trackers[i].length == 0 and state.pending is not None]

    def acting(self, trackers: list[Any]) -> list[int]:
        """The envs that may act this step (after ``exchange`` took in the replies): all but
        those awaiting their episode's first mask. When that is every env, wait for one
        (answered or refused by its timeout), so at least one acts."""
        pending = self.awaiting_first(trackers)
        if pending and len(pending) == len(self.masks.envs):
            self.wait(pending[0], trackers[pending[0]])
            self.masks.poll(trackers)  # the others' replies that came meanwhile
            pending = self.awaiting_first(trackers)
        return [i for i in range(len(self.masks.envs)) if i not in pending]

    def ask(self, env_id: int, env: Any, obs: dict, info: dict, episode: int, step: int) -> None:
        """Send this env's frame of ``step``, unless a request is in flight or this frame went already."""
        self.ask_many([(env_id, env, obs, info, episode, step)])

    def ask_many(self, asks: list[tuple[int, Any, dict, dict, int, int]]) -> None:
        """``ask`` for each ``(env_id, env, obs, info, episode, step)``, the frames that go in one query."""
        due = [a for a in asks if self.masks.envs[a[0]].pending is None and self.sent_step[a[0]] != a[5]]
        if not due:
            return
        self.masks.send_many(due)
        for env_id, _, obs, info, _, step in due:
            self.sent_step[env_id] = step
            if self.tracking is not None:
                self.tracking.sent(env_id, step, obs["rgb"], info.get("camera_pose"))

    def wait(self, env_id: int, tracker: Any) -> bool:
        """Wait for this env's request in flight. -> True when a new mask came (False: refused or timed out)."""
        state = self.masks.envs[env_id]
        if state.pending is None:
            return False
        replies = state.replies
        self.waits += 1
        self.masks.wait(env_id, tracker)
        return state.replies != replies

    def too_old(self, env_id: int, step: int) -> bool:
        return self.masks.envs[env_id].age(step) > self.max_age

    def exchange(self, envs: list[Any], current: list[tuple[dict, dict]], episodes: list[int],
                 steps: list[int], trackers: list[Any]) -> dict[int, int]:
        """One step's mask traffic for all envs. -> {env that waited: its mask's age when it chose to}."""
        self.masks.poll(trackers)

        def ask_all(ids: list[int]) -> None:
            self.ask_many([(i, envs[i], current[i][0], current[i][1], episodes[i], steps[i]) for i in ids])

        everyone = list(range(len(envs)))
        ask_all(everyone)  # all requests out before anyone waits: they share a batch
        if self.sync == "block":
            waited = {i: self.masks.envs[i].age(steps[i]) for i in everyone if self.masks.envs[i].pending is not None}
            for i in waited:
                self.wait(i, trackers[i])
            return waited
        if self.sync != "bounded":
            return {}
        waited = {i: self.masks.envs[i].age(steps[i]) for i in everyone if self.too_old(i, steps[i])}
        answered = [i for i in waited if self.wait(i, trackers[i])]
        again = [i for i in answered if self.too_old(i, steps[i])]
        ask_all(again)  # the reply waited for was too old itself: this frame's, then
        for i in again:
            self.wait(i, trackers[i])
        ask_all(list(waited))  # keep a request in flight (this frame's, unless it was just answered)
        return waited

    def figures(self) -> dict[str, float]:
        return {A.MASK_WAITS: float(self.waits)}
