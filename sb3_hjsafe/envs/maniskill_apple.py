"""The paper's humanoid task: ManiSkill's ``UnitreeG1PlaceAppleInBowl-v1`` as a gymnasium env with a failure signal.

A Unitree G1 upper body (legs fixed) stands at a kitchen counter; it should pick an apple with its right hand and
place it in a bowl to its right. ManiSkill simulates and renders it (SAPIEN); this adapter gives one environment
with numpy observations and the safety signal the package's pipeline reads:

* ``"image"``: the robot's head camera (uint8 ``(S, S, 3)``, 64 px by default, 112 / 224 configurable). Only this
  camera is rendered: ManiSkill's third-person ``base_camera`` is dropped, as it costs as much as the head camera on
  a software renderer and no agent here looks through it;
* ``"proprio"``: the positions and velocities of the robot's 25 joints (``(50,)``);
* ``"state"``: ManiSkill's own state observation (joints, hand pose, apple and bowl poses, grasp flag; ``(74,)``),
  privileged, for training a nominal policy; it is read in ManiSkill's state mode, so it cannot be combined with
  ``"image"``.

``info["failure"]``: a hand (palm or finger links, either hand) touches the bowl, from the simulator's contact
forces; ``info["success"]``: ManiSkill's own success (apple in the bowl, hand above it). No true margin exists, so
the failure classifier supplies one (``margin="classifier"``). The reward is ManiSkill's normalized dense reward.

Rendering needs a Vulkan device: on a machine without a GPU, :mod:`sb3_hjsafe.envs.software_vulkan` installs a
software one, which this env activates by itself when it finds it.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

#: what ``obs_keys`` may name
OBSERVATION_KEYS = ("image", "proprio", "state")
#: the links of each hand whose contact with the bowl is a failure
HAND_PARTS = ("palm", "zero", "one", "two", "three", "four", "five", "six")
HAND_LINKS = tuple(f"{side}_{part}_link" for side in ("left", "right") for part in HAND_PARTS)
N_JOINTS = 25
STATE_DIM = 74


def _maniskill_env_class() -> type:
    """ManiSkill's task with the head camera as its only sensor (imported here: SAPIEN needs Vulkan set up first)."""
    import torch

    from sb3_hjsafe.envs.software_vulkan import auto_activate

    auto_activate()
    try:
        from mani_skill.envs.tasks.humanoid.humanoid_pick_place import UnitreeG1PlaceAppleInBowlEnv
    except ImportError as error:
        raise ImportError("sb3_hjsafe/G1PlaceAppleInBowl-v0 needs ManiSkill: pip install 'sb3-hjsafe[maniskill]'") from error

    class HeadCameraOnly(UnitreeG1PlaceAppleInBowlEnv):  # type: ignore[misc, valid-type]
        @property
        def _default_sensor_configs(self) -> list:
            return []  # the robot's head camera is the agent's own sensor and stays

        def _initialize_episode(self, env_idx: Any, options: dict) -> None:
            super()._initialize_episode(env_idx, options)
            # ManiSkill's task stores robot_init_qpos_noise and never applies it: its joints start alike every episode.
            # The noise is drawn from torch's RNG, which ManiSkill seeds with the episode's seed around this call.
            if self.robot_init_qpos_noise > 0:
                qpos = self.agent.robot.get_qpos()
                self.agent.reset(qpos + self.robot_init_qpos_noise * torch.randn_like(qpos))

    return HeadCameraOnly


class G1PlaceAppleInBowlEnv(gym.Env):
    """ManiSkill's humanoid apple-in-bowl task, one environment, numpy in and out, with ``info["failure"]``.

    :param image_size: side of the head-camera image in pixels.
    :param obs_keys: what the agent sees (one key: that array alone; several: a ``Dict``); see the module doc.
    :param render_mode: ``"rgb_array"`` (the head camera frame) or ``None``.
    :param terminate_on_failure: end the episode at the first touch of the bowl; by default it goes on.
    :param contact_force: least contact force between a hand link and the bowl (N) that counts as a touch; smaller
        forces are the solver's residue between shapes that only come close.
    :param robot_init_qpos_noise: the standard deviation (rad) of Gaussian noise on the initial joint positions,
        drawn from the episode's seed (ManiSkill's task takes this option but does not apply it; this env does).
    :param sim_backend: ManiSkill's simulation backend: ``"auto"`` (the GPU where there is one), ``"cpu"``, ``"gpu"``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}
    #: the options that decide what an agent sees: evaluation takes a trained model's own
    observation_options = ("image_size", "obs_keys")

    def __init__(
        self,
        image_size: int = 64,
        obs_keys: tuple[str, ...] | str = ("image", "proprio"),
        render_mode: str | None = None,
        terminate_on_failure: bool = False,
        contact_force: float = 1e-3,
        robot_init_qpos_noise: float = 0.02,
        sim_backend: str = "auto",
    ) -> None:
        keys = (obs_keys,) if isinstance(obs_keys, str) else tuple(obs_keys)
        unknown = [key for key in keys if key not in OBSERVATION_KEYS]
        if not keys or unknown or len(set(keys)) != len(keys):
            raise ValueError(f"obs_keys must name distinct keys of {OBSERVATION_KEYS}, got {obs_keys!r}")
        if "state" in keys and "image" in keys:
            raise ValueError("obs_keys cannot hold both 'state' and 'image': the state is read in ManiSkill's state mode")
        if isinstance(image_size, bool) or not isinstance(image_size, int) or image_size < 16:
            raise ValueError(f"image_size must be an int of at least 16 pixels (64, 112, 224), got {image_size!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if not (isinstance(contact_force, int | float) and contact_force >= 0):
            raise ValueError(f"contact_force must be a number >= 0 (N), got {contact_force!r}")
        if sim_backend not in ("auto", "cpu", "gpu"):
            raise ValueError(f"sim_backend must be 'auto', 'cpu' or 'gpu', got {sim_backend!r}")
        self.image_size, self.obs_keys, self.render_mode = image_size, keys, render_mode
        self.terminate_on_failure, self.contact_force = terminate_on_failure, float(contact_force)
        self._needs_camera = "image" in keys or render_mode == "rgb_array"
        if "state" in keys and render_mode == "rgb_array":
            raise ValueError("render_mode='rgb_array' needs the camera, which the state mode does not render")
        camera = dict(width=image_size, height=image_size)
        self._ms = _maniskill_env_class()(
            obs_mode="rgb" if self._needs_camera else "state",
            sensor_configs=camera,
            reward_mode="normalized_dense",
            control_mode="pd_joint_delta_pos",
            robot_init_qpos_noise=robot_init_qpos_noise,
            sim_backend=sim_backend,
            # SAPIEN renders on the CPU's Vulkan device (software or not) where torch sees no CUDA device
            render_backend="gpu" if _cuda_available() else "cpu",
            num_envs=1,
        )
        parts: dict[str, spaces.Space] = {
            "image": spaces.Box(0, 255, (image_size, image_size, 3), dtype=np.uint8),
            "proprio": spaces.Box(-np.inf, np.inf, (2 * N_JOINTS,), dtype=np.float32),
            "state": spaces.Box(-np.inf, np.inf, (STATE_DIM,), dtype=np.float32),
        }
        self.observation_space = parts[keys[0]] if len(keys) == 1 else spaces.Dict({key: parts[key] for key in keys})
        low, high = self._ms.single_action_space.low, self._ms.single_action_space.high
        self.action_space = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        robot = self._ms.agent.robot
        self._hand_links = [robot.links_map[name] for name in HAND_LINKS]
        self._last_image: np.ndarray | None = None

    @property
    def maniskill_env(self) -> Any:
        """The ManiSkill env underneath (its ``agent``, ``apple``, ``bowl``, ``scene``)."""
        return self._ms

    def hand_bowl_force(self) -> float:
        """The largest contact force (N) between a hand link and the bowl now."""
        scene, bowl = self._ms.scene, self._ms.bowl
        forces = [0.0]
        for link in self._hand_links:
            force = _numpy(scene.get_pairwise_contact_forces(link, bowl)).reshape(-1, 3)[0]
            forces.append(float(np.linalg.norm(force)))
        return max(forces)

    def _observation(self, raw: Any) -> Any:
        parts: dict[str, np.ndarray] = {}
        if self._needs_camera:
            self._last_image = np.ascontiguousarray(_numpy(raw["sensor_data"]["head_camera"]["rgb"])[0].astype(np.uint8))
        for key in self.obs_keys:
            if key == "image":
                parts[key] = self._last_image  # type: ignore[assignment]
            elif key == "proprio":
                robot = self._ms.agent.robot
                parts[key] = np.concatenate([_numpy(robot.get_qpos())[0], _numpy(robot.get_qvel())[0]]).astype(np.float32)
            else:
                parts[key] = _numpy(raw)[0].astype(np.float32)
        return parts[self.obs_keys[0]] if len(parts) == 1 else parts

    def _info(self, raw_info: dict[str, Any], at_reset: bool = False) -> dict[str, Any]:
        # no physics step has run since a reset: the simulator's contacts are still those of the last step before it
        force = 0.0 if at_reset else self.hand_bowl_force()
        return {
            "failure": bool(force > self.contact_force),
            "success": bool(_numpy(raw_info["success"]).reshape(-1)[0]),
            "hand_bowl_force": force,
            "is_grasped": bool(_numpy(raw_info["is_grasped"]).reshape(-1)[0]),
        }

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        if options:
            raise ValueError(f"unknown reset option(s) {sorted(options)}; this env takes none")
        # ManiSkill draws an unseeded episode from torch's global RNG: every episode gets a seed of this env's own
        # generator instead, so that reset(seed=s) and the resets after it repeat
        episode_seed = seed if seed is not None else int(self.np_random.integers(2**31))
        raw, raw_info = self._ms.reset(seed=episode_seed)
        return self._observation(raw), self._info(raw_info, at_reset=True)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        command = np.asarray(action, dtype=np.float32).reshape(-1)
        if command.shape != self.action_space.shape or not np.isfinite(command).all():
            raise ValueError(
                f"an action is {N_JOINTS} joint-position deltas in [-1, 1] (ManiSkill's "
                f"pd_joint_delta_pos, normalized), got shape {np.asarray(action).shape}"
            )
        raw, reward, _, _, raw_info = self._ms.step(np.clip(command, -1.0, 1.0)[None])
        info = self._info(raw_info)
        return (
            self._observation(raw),
            float(_numpy(reward).reshape(-1)[0]),
            bool(info["failure"] and self.terminate_on_failure),
            False,
            info,
        )

    def render(self) -> np.ndarray | None:
        return self._last_image if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        self._ms.close()

    def settings(self) -> dict[str, Any]:
        """The environment's settings, as a plain dict."""
        return {
            "image_size": self.image_size,
            "obs_keys": self.obs_keys,
            "terminate_on_failure": self.terminate_on_failure,
            "contact_force": self.contact_force,
        }


def _cuda_available() -> bool:
    import torch

    return bool(torch.cuda.is_available())


def _numpy(value: Any) -> np.ndarray:
    """ManiSkill returns torch tensors (on the GPU with the GPU backend)."""
    if hasattr(value, "detach"):
        return value.detach().cpu().numpy()
    return np.asarray(value)


#: the phases of :class:`PickAndPlaceScript`: (name, last step of the phase, right-hand fingers closed)
SCRIPT_PHASES = (
    ("reach", 11, False),
    ("descend", 19, False),
    ("grasp", 27, True),
    ("lift", 37, True),
    ("carry", 55, True),
    ("lower", 65, True),
    ("release", 75, False),
    ("retreat", 10**9, False),
)
#: the arm joints the script moves (right shoulder pitch, roll, yaw, elbow pitch, roll), by active-joint index
RIGHT_ARM = (2, 4, 6, 8, 10)
#: the normalized delta range of ManiSkill's pd_joint_delta_pos: arm and torso joints, then the fingers (rad)
ARM_DELTA, FINGER_DELTA = 0.2, 0.5


class PickAndPlaceScript:
    """A scripted nominal for the apple-in-bowl task: reach, grasp, lift, carry, lower, release, with noise.

    It reads the apple and bowl poses from the simulator (privileged, as a policy trained on ``obs_keys="state"``
    does from its observation) and moves the right hand's TCP to way-points by damped least-squares inverse
    kinematics over the five right-arm joints. Each episode draws how high the hand carries the apple over the bowl's
    rim and how far it lowers it before letting go, plus a sideways offset; low draws make the hand touch the bowl,
    which is what a safety filter has to prevent. SB3's ``predict``.

    :param env: the (single) G1PlaceAppleInBowl env it drives.
    :param release_height: range of the TCP's height over the bowl's base when it lets go (m); ManiSkill's success
        needs it above 0.125 m.
    :param carry_height: range of the TCP's height over the bowl's base while it carries the apple across (m).
    :param lateral_noise: standard deviation of the sideways offset of the release point (m).
    :param action_noise: standard deviation of the Gaussian noise added to each normalized action.
    :param seed: seed of the noise.
    """

    def __init__(
        self,
        env: Any,
        release_height: tuple[float, float] = (0.03, 0.2),
        carry_height: tuple[float, float] = (0.08, 0.22),
        lateral_noise: float = 0.04,
        action_noise: float = 0.05,
        seed: int | None = 0,
    ) -> None:
        unwrapped = env.unwrapped
        if not isinstance(unwrapped, G1PlaceAppleInBowlEnv):
            raise TypeError(f"PickAndPlaceScript drives a G1PlaceAppleInBowl env, got {type(unwrapped).__name__}")
        for name, bounds in (("release_height", release_height), ("carry_height", carry_height)):
            if len(bounds) != 2 or not bounds[0] <= bounds[1]:
                raise ValueError(f"{name} must be a (low, high) range, got {bounds!r}")
        if lateral_noise < 0 or action_noise < 0:
            raise ValueError(f"lateral_noise and action_noise must be >= 0, got {lateral_noise!r}, {action_noise!r}")
        self.env = unwrapped
        self.release_height = (float(release_height[0]), float(release_height[1]))
        self.carry_height = (float(carry_height[0]), float(carry_height[1]))
        self.lateral_noise, self.action_noise = float(lateral_noise), float(action_noise)
        self.rng = np.random.default_rng(seed)
        ms = unwrapped.maniskill_env
        robot = ms.agent.robot
        self._model = robot._objs[0].create_pinocchio_model()
        self._tcp_index = [link.name for link in robot.get_links()].index("right_tcp_link")
        self._root = _numpy(robot.pose.p)[0].astype(np.float64)  # the root is fixed and not rotated
        self._low, self._high = (limits.astype(np.float64) for limits in _numpy(robot.get_qlimits())[0].T)
        names = [joint.name for joint in robot.get_active_joints()]
        self._closed = np.zeros(N_JOINTS)
        for index, name in enumerate(names):
            side, part = name.split("_")[:2]
            if side == "right" and part in ("one", "two", "three", "four", "five", "six"):
                # each finger joint closes towards its far limit (the open hand is all zeros)
                far = self._high[index] if abs(self._high[index]) > abs(self._low[index]) else self._low[index]
                self._closed[index] = far
        self._episode: dict[str, Any] = {}

    def phase(self, step: int) -> tuple[str, bool]:
        """The script's phase at an episode step: its name and whether the right hand is closed."""
        for name, last, closed in SCRIPT_PHASES:
            if step <= last:
                return name, closed
        raise AssertionError("the last phase never ends")

    def _new_episode(self) -> None:
        ms = self.env.maniskill_env
        self._episode = {
            "apple": _numpy(ms.apple.pose.p)[0].astype(np.float64),
            "release": self.rng.uniform(*self.release_height),
            "carry": self.rng.uniform(*self.carry_height),
            "offset": np.append(self.rng.normal(0.0, self.lateral_noise, 2), 0.0),
        }

    def _target(self, phase: str) -> np.ndarray:
        ms, episode = self.env.maniskill_env, self._episode
        apple, bowl = _numpy(ms.apple.pose.p)[0].astype(np.float64), _numpy(ms.bowl.pose.p)[0].astype(np.float64)
        grasp = np.array([-0.015, 0.0, 0.01])  # the TCP slightly behind and over the apple's centre closes around it
        if phase in ("reach", "descend"):
            return apple + grasp + (np.array([0.0, 0.0, 0.1]) if phase == "reach" else 0.0)
        if phase == "grasp":
            return episode["apple"] + grasp
        if phase == "lift":
            return episode["apple"] + np.array([0.0, 0.0, 0.15])
        over_bowl = bowl + episode["offset"]
        if phase == "carry":
            return over_bowl + np.array([0.0, 0.0, episode["carry"]])
        if phase in ("lower", "release"):
            return over_bowl + np.array([0.0, 0.0, episode["release"]])
        return bowl + np.array([0.0, 0.0, 0.3])

    def _inverse_kinematics(self, target: np.ndarray, qpos: np.ndarray, iterations: int = 30) -> np.ndarray:
        """Joint positions that bring the TCP to ``target`` (world frame), by damped least squares from ``qpos``."""
        model, arm, q = self._model, list(RIGHT_ARM), qpos.copy()
        goal = target - self._root
        for _ in range(iterations):
            model.compute_forward_kinematics(q)
            pose = model.get_link_pose(self._tcp_index)
            error = goal - pose.p
            if np.linalg.norm(error) < 1e-3:
                break
            model.compute_full_jacobian(q)
            rotation = pose.to_transformation_matrix()[:3, :3]
            jacobian = (rotation @ model.get_link_jacobian(self._tcp_index, local=True)[:3])[:, arm]
            step = jacobian.T @ np.linalg.solve(jacobian @ jacobian.T + 1e-4 * np.eye(3), error)
            q[arm] = np.clip(q[arm] + np.clip(step, -0.2, 0.2), self._low[arm], self._high[arm])
        return q

    def predict(
        self, observation: Any, state: Any = None, episode_start: np.ndarray | None = None, deterministic: bool = False
    ) -> tuple[np.ndarray, Any]:
        ms = self.env.maniskill_env
        step = int(_numpy(ms.elapsed_steps).reshape(-1)[0])
        if step == 0 or not self._episode:
            self._new_episode()
        phase, closed = self.phase(step)
        qpos = _numpy(ms.agent.robot.get_qpos())[0].astype(np.float64)
        wanted = self._inverse_kinematics(self._target(phase), qpos)
        wanted[11:] = self._closed[11:] if closed else 0.0
        action = np.empty(N_JOINTS)
        action[:11] = (wanted[:11] - qpos[:11]) / ARM_DELTA
        action[11:] = (wanted[11:] - qpos[11:]) / FINGER_DELTA
        if not deterministic and self.action_noise > 0:
            action += self.rng.normal(0.0, self.action_noise, N_JOINTS)
        return np.clip(action, -1.0, 1.0).astype(np.float32), state
