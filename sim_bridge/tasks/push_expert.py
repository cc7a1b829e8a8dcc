"""
Scripted demonstrator for the 'push' task that behaves like a human teleoperator.

An operational-space controller: a desired fingertip velocity in the table plane is turned into
joint velocities with the pseudo-inverse of the analytic Jacobian, plus a null-space pull to a
comfortable elbow/wrist posture. Phases:

1. approach: go to a pre-push point behind the puck on the puck-goal line. When the fingertip
   starts on the wrong side it circles the puck at a safe radius, clockwise or
   counter-clockwise: the short way when one is clearly shorter, otherwise the way drawn for
   the episode (two solutions in the demonstrations).
2. push: move along the puck-goal line, steering sideways to keep the fingertip behind the
   puck; slow down near the goal; re-approach if the puck slips away.
3. hold: once the puck is near the goal centre, back off a few centimetres and stay there.

Human-like traits: low-pass Gaussian noise on the unit action, occasional short pauses and a
per-episode pre-push stand-off.

Two styles (``EXPERT_STYLES``, ``make_expert(..., style=)``, ``record-demos --expert-style``):
'teleoperator', the demonstrator of the bundled bags, keeps the phase above with hysteresis and
draws its stand-off and push speed per episode, none of which is in the observation; 'markov'
acts on the current observation alone (the phase from the geometry at every step, the middle
of those ranges, white noise), keeping the pauses and the two ways round the puck.
"""

import numpy as np

from sim_bridge.tasks import push

CONTACT_DISTANCE = push.PUCK_RADIUS + push.FINGERTIP_RADIUS
CIRCLE_RADIUS = CONTACT_DISTANCE + 0.035  # circling radius: the fingertip clears the puck
HOLD_DISTANCE = 0.012  # stop pushing when the puck is this close to the goal centre
RESUME_DISTANCE = 0.022  # resume if the puck drifts out again
NULL_POSTURE = np.array([1.4, 1.0])  # comfortable elbow and wrist angles, rad
NULL_GAIN = 1.0  # 1/s, pull towards NULL_POSTURE in the Jacobian's null space
STANDOFF_RANGE = (0.012, 0.03)  # m beyond contact, the teleoperator's per-episode stand-off
PUSH_SPEED_RANGE = (0.10, 0.14)  # m/s, the teleoperator's per-episode push speed
MARKOV_STANDOFF = 0.021  # m, the middle of STANDOFF_RANGE
MARKOV_PUSH_SPEED = 0.12  # m/s, the middle of PUSH_SPEED_RANGE
MARKOV_HOLD_DISTANCE = 0.02  # markov style: hold while the puck is this close to the goal
EXPERT_STYLES = {'teleoperator': {}, 'markov': {'noise_smoothing': 0.0, 'memory': False}}


def joint_velocity(q, fingertip_velocity, posture):
    """
    Return joint velocities (rad/s) that move the fingertip at ``fingertip_velocity`` (m/s).

    The arm's third joint is redundant in the plane: its null space pulls the elbow and wrist
    towards ``posture`` (rad) at NULL_GAIN. Scaled down together when a joint would exceed
    push.MAX_JOINT_SPEED.
    """
    jac = push.fingertip_jacobian(q)
    # Damped least squares: stays bounded near the arm's stretched-out singularity.
    jjt = jac @ jac.T + 1e-4 * np.eye(2)
    pinv = jac.T @ np.linalg.inv(jjt)
    null = np.eye(3) - pinv @ jac
    pull = np.zeros(3)
    pull[1:] = NULL_GAIN * (posture - q[1:])
    qdot = pinv @ fingertip_velocity + null @ pull
    peak = np.max(np.abs(qdot)) / push.MAX_JOINT_SPEED
    return qdot / max(1.0, peak)


def _rotate(vector, angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([c * vector[0] - s * vector[1], s * vector[0] + c * vector[1]])


def _signed_angle(from_vec, to_vec):
    cross = from_vec[0] * to_vec[1] - from_vec[1] * to_vec[0]
    return float(np.arctan2(cross, np.dot(from_vec, to_vec)))


class PushExpert:
    """
    Noisy scripted teleoperator for ``PushTask``; ``act`` maps an observation to [-1, 1]^3.

    ``turn`` is the way round the puck drawn for the episode: +1 counter-clockwise, -1
    clockwise. Everything random comes from the generator given to ``reset``. ``memory``
    False is the 'markov' style's geometry-decided phase with a fixed stand-off and speed.
    """

    def __init__(self, env, rng=None, noise_std=0.08, noise_smoothing=0.7, pause_prob=0.02,
                 memory=True):
        """Keep the env's action bounds and the noise settings; draw the first episode."""
        self._bounds = env.unwrapped.action_bounds
        self.noise_std = noise_std
        self.noise_smoothing = noise_smoothing
        self.pause_prob = pause_prob
        self.memory = memory
        self.reset(rng)

    def reset(self, rng=None):
        """Start a new episode; ``rng`` is a numpy Generator, an int seed or None."""
        self._rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self.turn = 1.0 if self._rng.random() < 0.5 else -1.0  # +1: counter-clockwise
        # Drawn in both styles, so that they consume the generator alike.
        standoff = self._rng.uniform(*STANDOFF_RANGE)
        push_speed = self._rng.uniform(*PUSH_SPEED_RANGE)
        if not self.memory:
            standoff, push_speed = MARKOV_STANDOFF, MARKOV_PUSH_SPEED
        self._standoff = CONTACT_DISTANCE + standoff
        self._push_speed = push_speed
        self._phase = 'approach'
        self._hold_point = np.zeros(2)
        self._noise = np.zeros(3)
        self._pause_left = 0

    def act(self, obs):
        """Return the unit-space joint-velocity action for observation ``obs``."""
        obs = np.asarray(obs, dtype=np.float64)
        q = obs[push.OBS_JOINT_POS]
        velocity = self._fingertip_velocity(
            obs[push.OBS_FINGERTIP], obs[push.OBS_PUCK], obs[push.OBS_GOAL])
        unit = self._bounds.to_unit(joint_velocity(q, velocity, NULL_POSTURE))
        if self._pause_left > 0:
            self._pause_left -= 1
            unit = np.zeros(3)
        elif self._phase != 'hold' and self._rng.random() < self.pause_prob:
            self._pause_left = int(self._rng.integers(2, 6))
        a = self.noise_smoothing
        self._noise = a * self._noise + np.sqrt(1 - a * a) * self._rng.normal(
            0.0, self.noise_std, 3)
        return np.clip(unit + self._noise, -1.0, 1.0).astype(np.float32)

    def _fingertip_velocity(self, tip, puck, goal):
        if not self.memory:
            return self._markov_velocity(tip, puck, goal)
        to_goal = goal - puck
        distance = np.linalg.norm(to_goal)
        if self._phase == 'hold':
            if distance < RESUME_DISTANCE:
                return 4.0 * (self._hold_point - tip)
            self._phase = 'approach'
        elif distance < HOLD_DISTANCE:
            # Back off from the puck and keep the fingertip there, so jitter cannot nudge it.
            away = (tip - puck) / max(np.linalg.norm(tip - puck), 1e-6)
            self._hold_point = puck + (CONTACT_DISTANCE + 0.04) * away
            self._phase = 'hold'
            return 4.0 * (self._hold_point - tip)
        direction = to_goal / max(distance, 1e-6)
        rel = tip - puck
        if self._phase == 'push':
            along = -np.dot(rel, direction)  # how far behind the puck the fingertip is
            lateral = np.dot(rel, np.array([-direction[1], direction[0]]))
            if along > self._standoff + 0.02 or abs(lateral) > 0.8 * CONTACT_DISTANCE:
                self._phase = 'approach'
            else:
                normal = np.array([-direction[1], direction[0]])
                return self._push_velocity(distance, direction, lateral, normal)
        return self._approach_velocity(tip, puck, direction)

    def _markov_velocity(self, tip, puck, goal):
        """Hold near the goal, push when behind the puck, else approach: no phase kept."""
        to_goal = goal - puck
        distance = np.linalg.norm(to_goal)
        if distance < MARKOV_HOLD_DISTANCE:
            away = (tip - puck) / max(np.linalg.norm(tip - puck), 1e-6)
            return 4.0 * (puck + (CONTACT_DISTANCE + 0.04) * away - tip)
        direction = to_goal / max(distance, 1e-6)
        rel = tip - puck
        along = -np.dot(rel, direction)
        normal = np.array([-direction[1], direction[0]])
        lateral = np.dot(rel, normal)
        if 0.0 < along <= self._standoff + 0.01 and abs(lateral) <= 0.5 * CONTACT_DISTANCE:
            return self._push_velocity(distance, direction, lateral, normal)
        return self._approach_velocity(tip, puck, direction)

    def _push_velocity(self, distance, direction, lateral, normal):
        """Along the puck-goal line, slowing near the goal, steering to stay behind the puck."""
        speed = float(np.clip(2.0 * distance, 0.03, self._push_speed))
        return speed * direction - 6.0 * lateral * normal

    def _approach_velocity(self, tip, puck, direction):
        rel = tip - puck
        remaining = _signed_angle(rel, -direction)  # rotation from the tip to the pre-push side
        if abs(remaining) > np.deg2rad(35.0):
            # Near the far side both ways round are about as long: use the episode's way.
            if abs(abs(remaining) - np.pi) > np.deg2rad(40.0):
                turn = np.sign(remaining)
            else:
                turn = self.turn
            left = np.mod(turn * remaining, 2.0 * np.pi)
            radius = max(CIRCLE_RADIUS, min(np.linalg.norm(rel), CIRCLE_RADIUS + 0.05))
            bearing = rel / max(np.linalg.norm(rel), 1e-6)
            target = puck + radius * _rotate(bearing, turn * min(np.deg2rad(50.0), left))
        else:
            target = puck - self._standoff * direction
            if self.memory and np.linalg.norm(target - tip) < 0.012:
                self._phase = 'push'
        velocity = 5.0 * (target - tip)
        speed = np.linalg.norm(velocity)
        return velocity * min(1.0, 0.35 / max(speed, 1e-9))
