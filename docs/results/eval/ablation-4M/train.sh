#!/usr/bin/env bash
# History ablation: the same recipe as track-1, 4M env steps, H in {0,1,5,10}.
# (It ran the binary of its day, whose embedded default was plain PPO; today's default imitates
# demonstrations recorded at H = 5 and refuses another H: add --config configs/ppo.toml.)
cd /work/main
for h in 0 1 5 10; do
  nice -n 19 /work/runs/roverfly-learner-abl --local --runs-dir /work/runs --set run_name=abl-h$h \
    --set env.observation.history=$h --set total_env_steps=4000000 --set rollout.num_envs=64 \
    --set ppo.lr=3e-4 --set ppo.lr_schedule=linear --set ppo.clip=0.1 --set ppo.clip_schedule=constant \
    --set ppo.epochs=5 --set ppo.target_kl=0.03 --set eval.every_updates=10 --set eval.episodes=16 --quiet \
    > /work/runs/abl-h$h.log 2>&1
done
