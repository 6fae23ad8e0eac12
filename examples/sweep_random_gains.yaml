# Random samples (seeded) of the adaptive controller's gains: Omega_c log-uniform in [2, 8]
# rad/s, mu uniform in [0.5, 0.95], 24 draws. The same study could be written in TOML.
#
#   coflex sweep examples/sweep_random_gains.yaml
#   coflex sweep examples/sweep_random_gains.yaml --report
name: random_gains
scenario: adaptive
metrics: [rms_position_error_mm, peak_torque_nm, final_a_hat]
settings:
  stop_time: 22.0
parameters:
  omega_c: {log_uniform: [2.0, 8.0]}
  mu: {uniform: [0.5, 0.95]}
samples: 24
seed: 2024
report:
  - file: sweep_random_omega_c.png
    x: omega_c
    metrics: [rms_position_error_mm, peak_torque_nm]
    lines: false
  - file: sweep_random_mu.png
    x: mu
    metrics: [rms_position_error_mm, peak_torque_nm]
    lines: false
