task: pickplace
obs_layout: grip_pos3,object_pos3,object_rel_pos3,gripper_state2,object_rot3,object_velp3,object_velr3,grip_velp3,gripper_vel2
obs_dim: 25
goal_dim: 3
action_dim: 4
training_env_steps: 3200000
training_epochs: 40
seed: 1
measured_success: 0.92
eval_episodes: 1000
train_wall_seconds: 16439.822659133
source: ivpost her train experiments/her_pickplace.yaml
