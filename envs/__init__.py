"""The simulated world: pybullet scenes, quadrotor dynamics, ToF and IMU models, Gymnasium envs."""
