"""Fly an ONNX policy in the original Python/MuJoCo environment (github.com/mintaeshkim/roverfly at
78e266fbb23c27787710b922476c950abaa47de4, the paper-time configuration: random references and
offsets, the initial perturbation, the random masses, cable and rotor lag, the 2 m/s bound).
Setup (README.md beside this file): that commit's tree unpacked to ROOT, this file copied to
ROOT/run_original.py, and a Python 3.11 venv with mujoco==3.2.7 gymnasium==0.29.1 "numpy<2"
scipy==1.13.1 "pandas<2.3" "matplotlib<3.10" onnxruntime glfw imageio.

usage: run_original.py SEED EPISODES COND OUT.csv [POLICY.onnx]     COND: nopayload | payload
(POLICY: default the published payload_tvec_filter_11.onnx)
nopayload: m_P = 0, L = 0 after the randomiser's own draws (as 4df8938 hard-coded them);
payload: m_P = 0.2, L = 1 (the paper's condition).  Actions clipped to [-1, 1] as SB3's predict does.
FRESH_QUEUE=1: the delay queue cleared at every reset (the original carries it from one episode
into the next).  MAX_SECONDS=T: each episode stopped at T s of flight, recorded as "horizon"
(for counting the losses of the start alone, 15 times faster than whole 30 s episodes).
HOOK_GAP=1: one more column, hook_gap, the largest distance between the payload body and the
quadrotor's origin (where the hook sits) after the first second (with COND nopayload: how far
the weightless body on the zero-length rope strays from the hook); 0 for an episode that ends
within its first second.
"""
import os, sys, time, io, contextlib
import numpy as np
root = os.path.dirname(os.path.abspath(__file__))
os.chdir(os.path.join(root, "train"))
sys.path[:0] = [root, os.path.join(root, "envs")]
import onnxruntime as ort
from envs.quadrotor_payload_env import QuadrotorPayloadEnv
from envs.utils import env_randomizer as er

seed, n, cond, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
policy = os.path.abspath(sys.argv[5]) if len(sys.argv) > 5 else os.path.join(root, "train", "payload_tvec_filter_11.onnx")
fresh = os.environ.get("FRESH_QUEUE") == "1"
max_seconds = float(os.environ.get("MAX_SECONDS", "inf"))
hook_gap = os.environ.get("HOOK_GAP") == "1"
mass, length = (0.0, 0.0) if cond == "nopayload" else (0.2, 1.0)

orig = er.EnvRandomizer.randomize_env
def randomize(self, model):
    model, _, _, tu, td = orig(self, model)
    pid = self.payload_body_id
    model.body_ipos[pid] = self._default_hook_core_site_pos + np.array([0, 0, -length])
    model.body_mass[pid] = mass
    model.tendon_range[0][1] = length
    return model, mass, length, tu, td
er.EnvRandomizer.randomize_env = randomize

with contextlib.redirect_stdout(io.StringIO()):
    env = QuadrotorPayloadEnv(env_num=seed)
env.is_record_action = False
env.is_record_xP = False
np.random.seed(seed)
so = ort.SessionOptions(); so.intra_op_num_threads = 1; so.inter_op_num_threads = 1
sess = ort.InferenceSession(policy, so)
iname = sess.get_inputs()[0].name
with open(out, "w") as f:
    f.write("episode,steps,end,end_time,pos_err,vel_err,rmse" + (",hook_gap" if hook_gap else "") + "\n")
    for ep in range(n):
        t0 = time.time()
        sink = io.StringIO()
        with contextlib.redirect_stdout(sink):
            obs, _ = env.reset()
            if fresh:
                for e in env.action_queue:
                    e[0], e[1] = env.data.time, env.action_offset
            se, k, end, gap = 0.0, 0, "truncated", 0.0
            while True:
                a = sess.run(None, {iname: obs.astype(np.float32)[None]})[0][0]
                a = np.clip(a, -1.0, 1.0)
                obs, r, term, trunc, info = env.step(a)
                k += 1
                xP = env.data.qpos[7:10]; vP = env.data.qvel[6:9]
                ts = env.timestep - 1
                i = min(ts, env.max_timesteps - 1)
                ep_ = np.linalg.norm(xP - env.xPd[i]); ev = np.linalg.norm(vP - env.vPd[i])
                se += ep_ ** 2
                if hook_gap and env.time_in_sec > 1.0:
                    gap = max(gap, np.linalg.norm(xP - env.data.qpos[0:3]))
                if not term and env.time_in_sec >= max_seconds - 1e-9:
                    end = "horizon"
                    break
                if term:
                    msg = sink.getvalue()
                    end = ("truncated" if "Max time" in msg else "pos" if "Pos error" in msg
                           else "vel" if "Vel error" in msg else "att" if "Att error" in msg
                           else "crash" if "Crashed" in msg else "other")
                    break
        f.write(f"{ep},{k},{end},{env.time_in_sec:.2f},{ep_:.4f},{ev:.4f},{np.sqrt(se / k):.5f}"
                + (f",{gap:.6f}" if hook_gap else "") + "\n")
        f.flush()
        print(ep, k, end, round(env.time_in_sec, 2), round(np.sqrt(se / k), 4), f"{time.time() - t0:.1f}s", flush=True)
