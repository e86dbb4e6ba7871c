"""The 3D view's Replay panel: a stored episode's steps under a scrubber, Play / Pause, and
"Back to live". Watchers may scrub too: nothing here moves the robot."""

from __future__ import annotations

from typing import TYPE_CHECKING

from control.view.replay import EpisodeReplay, ReplayClock

if TYPE_CHECKING:
    from control.view.viser import RobotView


class ReplayPanel:
    def __init__(self, view: RobotView, replay: EpisodeReplay) -> None:
        self.view, self.replay = view, replay
        gui = view.server.gui
        self.folder = gui.add_folder("Replay")
        with self.folder:
            gui.add_markdown(f"Episode `{replay.episode_id}`: {replay.num_steps} steps at "
                             f"{replay.fps} Hz")
            self.slider = gui.add_slider("step", 0, max(replay.num_steps - 1, 1), 1, 0)
            self.play = gui.add_button("Play")
            live = gui.add_button("Back to live")
        # The clock moves the scrubber, whose callback draws: one way to a step, whoever
        # moves it.
        self.clock = ReplayClock(replay.num_steps, replay.fps, self._seek)
        self.slider.on_update(lambda _: self.show(int(self.slider.value)))
        self.play.on_click(lambda _: self.toggle())
        live.on_click(lambda _: view.end_replay())

    def _seek(self, step: int) -> None:
        # Viser's setter, which sends the value and calls the scrubber's callback (its
        # stubs declare the property read-only).
        self.slider.value = step  # type: ignore[misc]

    def toggle(self) -> None:
        if self.clock.playing:
            self.clock.pause()
            self.play.label = "Play"
        else:
            self.play.label = "Pause"
            self.clock.play()

    def show(self, step: int) -> None:
        """The episode at ``step``: the follower, the leader and the proposal, and the
        status line; nothing once the panel was closed (a late tick of the clock)."""
        view = self.view
        with view._drawing:
            if view._replay is not self:
                return
            self.clock.moved_to(step)
            frame = self.replay.frame(step)
            view._draw(frame.follower, frame.base_pose, frame.leader, frame.chunk)
            if step >= self.replay.num_steps - 1 and not self.clock.playing:
                self.play.label = "Play"  # played to the end (said before the step is)
            view.status.content = self.replay.describe(step)

    def close(self) -> None:
        self.clock.close()
        self.folder.remove()
