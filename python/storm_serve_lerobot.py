"""A LeRobot robot loop driven by `storm serve`, through openpi's websocket client.

LeRobot's own async inference (PolicyServer / RobotClient) sends pickled Python objects over
gRPC; `storm serve` speaks openpi's msgpack protocol instead (no pickle anywhere). This adapter
gives a LeRobot control loop the `select_action(observation)` / `reset()` interface of a LeRobot
policy, on top of openpi's `WebsocketClientPolicy`:

    from storm_serve_lerobot import StormServePolicy
    policy = StormServePolicy("127.0.0.1", 8000, prompt="open the drawer", api_key=None)
    policy.reset(seed=0)
    while True:
        obs = robot.get_observation()          # LeRobot: motor values + camera frames
        robot.send_action(policy.action_dict(obs))

It needs `openpi-client` and numpy (scripts/setup-serve.sh makes such a venv), not lerobot.

Observations are accepted in either of LeRobot's two layouts:
- a dataset frame / processed batch: `observation.state` (vector), `observation.environment_state`
  (for `state` policies) and `observation.images.<camera>` (H×W×3 uint8, or C×H×W floats in [0, 1] as LeRobot's dataset
  returns them, with or without a batch axis of 1);
- a robot's `get_observation()`: one float per motor (`<motor>.pos`, ...) in the robot's key
  order, and the camera frames under the camera names (H×W×3 uint8).

Each message carries every frame seen since the previous one, so a policy trained with a frame
history sees consecutive frames, exactly as in `storm rollout`.
"""

import numpy as np
from openpi_client import websocket_client_policy


def _image(x):
    """H×W×3 uint8 from LeRobot's HWC uint8 or (1×)C×H×W float [0, 1] (a numpy array or tensor)."""
    a = np.asarray(x.cpu().numpy() if hasattr(x, "cpu") else x)
    if a.ndim == 4 and a.shape[0] == 1:
        a = a[0]
    if a.ndim == 3 and a.shape[0] == 3 and a.shape[-1] != 3:
        a = np.transpose(a, (1, 2, 0))
    if a.dtype != np.uint8:
        a = np.clip(np.rint(a.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(a)


class StormServePolicy:
    def __init__(self, host, port, prompt, api_key=None, camera=None):
        self.client = websocket_client_policy.WebsocketClientPolicy(host=host, port=port, api_key=api_key)
        self.metadata = self.client.get_server_metadata()
        self.camera = camera or self.metadata["camera"]
        self.prompt = prompt
        self.seed = 0
        self.reset()

    def reset(self, seed=0):
        """Start an episode: the next message resets the server's history for this connection."""
        self.seed = seed
        self._frames = []
        self._queue = []
        self._first = True

    def _to_storm(self, obs):
        if "observation.state" in obs:
            state = np.asarray(obs["observation.state"], np.float32).reshape(-1)
        else:
            state = np.array(
                [float(v) for k, v in obs.items() if np.ndim(v) == 0], np.float32
            )
        frame = {"state": state}
        if "observation.environment_state" in obs:
            frame["environment_state"] = np.asarray(obs["observation.environment_state"], np.float64).reshape(-1)
        if self.camera is not None:
            for key in (f"observation.images.{self.camera}", self.camera):
                if key in obs:
                    frame["image"] = _image(obs[key])
                    break
            else:
                raise KeyError(f"no image of camera {self.camera!r} in the observation")
        return frame

    def select_action(self, obs):
        """The action for this step (a float32 vector); queries the server once per chunk."""
        self._frames.append(self._to_storm(obs))
        if not self._queue:
            msg = {
                "observation/state": np.stack([f["state"] for f in self._frames]),
                "prompt": self.prompt,
            }
            if all("environment_state" in f for f in self._frames):
                msg["observation/environment_state"] = np.stack([f["environment_state"] for f in self._frames])
            if self.camera is not None:
                msg[f"observation/images/{self.camera}"] = np.stack([f["image"] for f in self._frames])
            if self._first:
                msg["reset"] = True
                msg["seed"] = self.seed
                self._first = False
            self._queue = list(self.client.infer(msg)["actions"])
            self._frames = []
        return self._queue.pop(0)

    def action_dict(self, obs, names=None):
        """`select_action` as the `{"<motor>.pos": value}` dict a LeRobot robot's `send_action`
        takes; `names` defaults to the observation's scalar keys, in order."""
        a = self.select_action(obs)
        names = names or [k for k, v in obs.items() if np.ndim(v) == 0]
        if len(names) != len(a):
            raise ValueError(f"{len(a)} action values for {len(names)} motors {names}")
        return {k: float(v) for k, v in zip(names, a)}
