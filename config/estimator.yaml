# busenergy_ros estimator parameters for the bundled (SYNTHETIC) demonstrator-like 12 m city bus.
# The same file works for `ros2 run busenergy_ros estimator --ros-args --params-file F` and for
# the command-line tools (`replay`, `diagnose`, ...). Doubles must be written with a decimal
# point (ROS 2 Jazzy refuses 15000 for a double). Relative file names are resolved against the
# folder of this file. Every parameter is documented in README.md ("Parameters").
estimator:
  ros__parameters:
    vehicle:
      # Declared mass [kg]: curb mass + driver + a nominal passenger load. The real load varies
      # from stop to stop; the node's online adaptation estimates it.
      mass_kg: 15000.0
      # m_eff / m: rotating inertia of wheels and driveline (paper: 1.02 for buses).
      rotating_mass_factor: 1.02
      # Frontal area A_f [m^2] (2.55 m wide x ~3.2 m high).
      frontal_area_m2: 8.2
      # Hand-set drag coefficient and rolling resistance (before calibration; see
      # fit_coastdown for values from coastdown runs).
      drag_coefficient: 0.70
      rolling_resistance_coefficient: 0.0085
      # Dynamic rolling radius of the driven wheels [m] (275/70 R22.5).
      wheel_radius_m: 0.48
      # Motor turns per wheel turn (central motor, rear-axle reduction).
      gear_ratio: 6.2
      # Largest passenger load above the declared mass [kg] (bounds the online mass estimate).
      max_payload_kg: 6000.0
    powertrain:
      # Dynamometer loss map P_ptloss(motor speed, motor torque) [W]; empty = constant
      # efficiencies below.
      loss_map_file: loss_map.csv
      drive_efficiency: 0.90
      regen_efficiency: 0.85
      # Net power into the battery is capped here [W]; friction brakes take the rest.
      max_regen_power_w: 150000.0
      # Below this speed nothing is regenerated [m/s].
      regen_min_speed_mps: 1.5
      # Constant auxiliary load counted in the measured dc_power [W].
      aux_power_w: 0.0
      # Torque-limit curve min(T_max, P_max / omega).
      max_motor_torque_nm: 2500.0
      max_motor_power_w: 250000.0
    environment:
      headwind_mps: 0.0
      gravity_mps2: 9.81
    # Route profile (distance, elevation from a height map, speed limits, stops).
    route_file: reference_route.csv
    route:
      grade_smoothing_m: 40.0
    estimator:
      # Window of the centred least-squares line diagnose fits effects through (offline).
      derivative_window_samples: 11
      # Live speed/acceleration filter: Savitzky-Golay fit through the last N speed samples,
      # evaluated at the window centre ((N - 1)/2 samples = 1.3 s back at 10 Hz); the slope
      # polynomial's order (1 = least-squares line). Chosen by bench/bench_fidelity.py.
      filter_window_samples: 27
      filter_polynomial_order: 5
      # Prior speed-noise std [m/s]; the node estimates it from the data as it drives.
      speed_noise_mps: 0.03
      # Remove the acceleration-noise bias from the discharged/regenerated energy split.
      energy_variance_correction: true
      # Published power: the slope order (5, 3 or 1) that fits the measured power best so far.
      power_order_selection: true
      negative_speed_tolerance_mps: 0.2
      max_speed_mps: 40.0
      max_gap_s: 1.0
      max_abs_power_w: 1000000.0
      # A stamp more than this [s] before the previous one (bag restarted, clock jump) resets
      # the trip state; smaller backward steps are just rejected samples.
      reset_backwards_s: 2.0
    adaptation:
      # Online RLS adaptation of mass and rolling resistance from the measured dc_power (feeds
      # energy_to_go; predicted_power always uses the declared model above).
      enabled: true
      # Forgetting factor per used (driving) sample: memory ~1000 samples = 100 s at 10 Hz.
      forgetting_factor: 0.999
      # Prior standard deviation of the mass around vehicle.mass_kg [kg].
      initial_mass_std_kg: 3000.0
    energy_to_go:
      # Planned speed profile: acceleration and deceleration [m/s^2], distance step [m].
      accel_mps2: 1.0
      decel_mps2: 1.1
      step_m: 10.0
      # Multiplier on the route's stop_dwell_s (aux energy while standing at stops).
      stop_dwell_scale: 1.0
      # Recompute the energy-to-go table with the adapted model this often [s].
      recompute_period_s: 10.0
      # energy_to_go / soc_at_route_end publish rate [Hz] (at least 1 Hz).
      publish_rate_hz: 1.0
      # Floor of the energy_to_go band half-width [% of the prediction].
      model_error_pct: 5.0
      # Blend with the consumption observed so far: scale the remaining energy by
      # 1 + (r - 1) f / (f + f0), r = measured / planned energy of the covered distance,
      # f = covered share of the route, f0 = this value (0.0 disables).
      observed_ratio_prior_fraction: 0.1
    diagnostics:
      # An input silent for longer than this [s] is stale (velocity: WARN).
      stale_timeout_s: 2.0
      # Window [s] of the "in window" figures (rates, rejected samples).
      window_s: 10.0
    battery:
      # Usable battery energy [kWh] for soc_at_route_end; 0.0 = capacity [Ah] x voltage [V]
      # from the battery topic.
      usable_energy_kwh: 0.0
