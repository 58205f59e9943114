"""Load a shipped agent and record its episodes as MP4s with Gymnasium's RecordVideo.

    python examples/play_pretrained.py                        # one full episode into runs/examples/videos
    python examples/play_pretrained.py --tiny                 # 10 steps into a temporary folder

Without a display, `import pomdp_envs` picks a headless OpenGL backend (MUJOCO_GL=egl, else osmesa);
RecordVideo writes the MP4 through moviepy. scripts/enjoy.py does the same for any saved agent.
"""

import argparse
import tempfile
from pathlib import Path

import gymnasium as gym
import torch
from gymnasium.wrappers import RecordVideo

import pomdp_envs  # noqa: F401  (registers the pomdp_envs/ ids; headless rendering)
from futuredd_agent import FutureDD

AGENT = Path(__file__).resolve().parent.parent / "pretrained" / "hopper-medium-expert-v1-D2-futuredd"

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--tiny", action="store_true", help="10 steps, into a temporary folder")
parser.add_argument("--agent", default=str(AGENT))
parser.add_argument("--videos", help="where the MP4s go (default: runs/examples/videos; --tiny: a temporary one)")
args = parser.parse_args()
torch.set_num_threads(1)

videos = args.videos or (Path(tempfile.mkdtemp()) / "videos" if args.tiny else "runs/examples/videos")
env = gym.make("pomdp_envs/Hopper-D2-v0", render_mode="rgb_array", max_episode_steps=10 if args.tiny else None)
env = RecordVideo(env, videos, episode_trigger=lambda episode: True, name_prefix="hopper-d2-futuredd")
agent = FutureDD.load(args.agent, env=env)

obs, _ = env.reset(seed=0)
state, episode_start, done, total = None, True, False, 0.0
while not done:
    action, state = agent.predict(obs, state=state, episode_start=[episode_start])
    obs, reward, terminated, truncated, _ = env.step(action)
    episode_start, done, total = False, terminated or truncated, total + float(reward)
env.close()  # writes the last episode's video
print(f"return {total:.1f}; videos: {', '.join(str(p) for p in sorted(Path(videos).glob('*.mp4')))}")
