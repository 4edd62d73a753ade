"""The fast paths of the arena and the recorder change no bit of what they produce.

- The reference recording (``opfor record behaviors/killbox_fsm.yaml``: default arena, seed 0)
  keeps its hashes: its first shard is recorded here and compared with the checksums the 1M-step
  reference dataset had before any of the speed work (its dataset sha256 was 0c9f4281...).
- A plain kill-box, stepped through pymunk's public API and the per-ray ``first_hit`` kernel the
  way the env first did, gives the same observations, rewards and events bit for bit as
  ``KillBoxEnv`` over many episodes of the reference machine and of random actions.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pymunk

from opfor.arena import VOCABULARY, ArenaConfig, KillBoxEnv, episode_seed
from opfor.arena.raycast import first_hit
from opfor.behavior import load_behavior
from opfor.data import record_dataset

ROOT = Path(__file__).resolve().parents[1]
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"

# Checksums of shard 0 (episodes 0-49) of the reference recording, as recorded on the development
# machine's image before the speed work. They depend on libm's sin/cos/atan2, i.e. on that image.
REFERENCE_SHARD0_SHA256 = "f4af11c6d6a8c67434f83e7d4d8f0412b09832f73b2e082496bb4097fd22a1e2"
REFERENCE_SHARD0_OBS_SHA256 = "17c38aa3c2608594d320cc498019e6cfea2ac1c5a6ff974381e570245afb2883"


def test_reference_recording_keeps_its_hashes(tmp_path):
    out = record_dataset(FSM, tmp_path / "ref", steps=50_000, seed=0, workers=1, progress=False)
    meta = json.loads((out / "meta.json").read_text())
    shard = json.loads((out / "shards" / "shard-00000" / "shard.json").read_text())
    assert shard["files"]["obs.npy"]["sha256"] == REFERENCE_SHARD0_OBS_SHA256
    assert meta["shards"][0]["sha256"] == REFERENCE_SHARD0_SHA256


class PlainKillBox(KillBoxEnv):
    """The kill-box built and stepped through pymunk's public API, one ``first_hit`` per ray."""

    def _place_soldiers(self) -> None:
        s = self.config.soldiers
        lo, hi = s.wall_margin, self.config.size - s.wall_margin
        centre = self.config.size / 2
        xs, ys = np.empty(0), np.empty(0)
        while len(xs) < s.count:
            for x, y in self.np_random.uniform(lo, hi, size=(64, 2)).tolist():
                if (x - centre) ** 2 + (y - centre) ** 2 < s.spawn_clearance**2:
                    continue
                if len(xs) and np.min((xs - x) ** 2 + (ys - y) ** 2) < s.min_spacing**2:
                    continue
                xs, ys = np.append(xs, x), np.append(ys, y)
                if len(xs) == s.count:
                    break
        self.soldier_x, self.soldier_y, self.soldier_side = xs, ys, self._default_sides

    def _build_space(self, position: tuple[float, float]) -> None:
        c = self.config
        space = pymunk.Space()
        lo, hi = -1.0, c.size + 1.0
        for a, b in (((lo, lo), (hi, lo)), ((hi, lo), (hi, hi)), ((hi, hi), (lo, hi)), ((lo, hi), (lo, lo))):
            wall = pymunk.Segment(space.static_body, a, b, 1.0)
            wall.collision_type, wall.friction = 2, 0.0
            space.add(wall)
        self._soldier_shapes = []
        for x, y in zip(self.soldier_x.tolist(), self.soldier_y.tolist(), strict=True):
            shape = pymunk.Circle(space.static_body, c.soldiers.radius, offset=(x, y))
            shape.collision_type, shape.friction = 3, 0.0
            self._soldier_shapes.append(shape)
            space.add(shape)
        body = pymunk.Body(1.0, float("inf"))
        body.position = position
        shape = pymunk.Circle(body, c.agent.radius)
        shape.collision_type, shape.friction = 1, 0.0
        space.add(body, shape)
        space.on_collision(1, 2, begin=self._on_wall_contact)
        self.space, self.agent = space, body

    def _observe(self) -> np.ndarray:
        c = self.config
        p = self.agent.position
        obs = np.zeros(self.observation_space.shape, np.float32)
        for i, off in enumerate(self._offsets):
            a = self.heading + off
            t, j, wall = first_hit(
                p.x,
                p.y,
                math.cos(a),
                math.sin(a),
                c.sensor.range,
                self.soldier_x,
                self.soldier_y,
                self.alive,
                c.soldiers.radius,
                self._walls,
            )
            obs[5 * i] = t / c.sensor.range
            obs[5 * i + (4 if wall else 2 + self.soldier_side[j] if j >= 0 else 1)] = 1.0
        obs[-2] = self.ammo / c.weapon.magazine
        obs[-1] = 1.0 if self.shots_since_reload else 0.0
        return obs

    def step(self, action: int):
        c = self.config
        a = int(action)
        self.last_events = 0
        reward = 0.0
        if a == 5:
            reward = self._fire()
        elif a == 6:
            reward = self._reload()
        speed = c.agent.forward_speed if a == 1 else -c.agent.backward_speed if a == 2 else 0.0
        turn = math.radians(c.agent.turn_rate) * c.dt
        turn = turn if a == 3 else -turn if a == 4 else 0.0
        self._new_wall_contacts = 0
        for _ in range(c.process_interval):
            self.heading += turn
            self.agent.velocity = (speed * math.cos(self.heading), speed * math.sin(self.heading))
            self.space.step(c.dt)
        self.heading = math.remainder(self.heading, math.tau)
        if self._new_wall_contacts:
            reward += c.rewards.wall_hit * self._new_wall_contacts
            self.last_events |= 1 << 6
        self.stats.steps += 1
        terminated = self._n_enemies > 0 and self.enemies_left == 0
        truncated = not terminated and self.stats.steps >= c.episode_steps
        return self._observe(), reward, terminated, truncated, {}


def test_fast_env_equals_the_plain_one_bit_for_bit():
    config = ArenaConfig()
    fast, plain = KillBoxEnv(config), PlainKillBox(config)
    fsm = load_behavior(FSM, VOCABULARY)
    rng = np.random.default_rng(0)
    steps = 0
    for k in range(6):
        seed = episode_seed(7, k)
        obs, _ = fast.reset(seed=seed)
        want, _ = plain.reset(seed=seed)
        np.testing.assert_array_equal(fast.soldier_x, plain.soldier_x)
        fsm.reset()
        # Odd episodes act at random (more walls, turns and reloads than the machine does).
        for _ in range(600):
            np.testing.assert_array_equal(obs, want)
            a = fsm.act(fast.percept_reader.read(obs)) if k % 2 == 0 else int(rng.integers(7))
            obs, r, term, trunc, _ = fast.step(a)
            want, r_plain, term_plain, trunc_plain, _ = plain.step(a)
            assert (r, term, trunc, fast.last_events) == (r_plain, term_plain, trunc_plain, plain.last_events)
            assert fast.agent_pose == plain.agent_pose
            steps += 1
            if term or trunc:
                break
    assert steps > 2000
