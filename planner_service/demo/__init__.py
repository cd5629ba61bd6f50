"""The demo world: a small seeded driving simulator in which the `demo` preset learns to drive.

- `road`: procedural roads (straight, arcs, S-curves; 2-3 lanes of 3.5 m) and their Frenet coordinates;
- `world`: the roads with traffic (IDM following, some lane changes, some vehicles that do not yield), an
  expert ego driver (pure pursuit, speed keeping and IDM following, lane changes on a route command when the
  target lane is free), episodes recorded at 2 Hz;
- `cameras`: the six pinhole cameras of the rig, a numpy/OpenCV renderer at any image size, and the mosaics by
  one of `IMAGE_PATHS` (the service's JPEG path, or rendered straight at the view size);
- `data`: samples in the planner's frame and units (history mosaics, ego states, 12 future poses, normalized
  actions, future frames) and the precomputed latent dataset the trainer reads;
- `autoencoder`: the demo VAE trained as an autoencoder, and the frozen encoder a run's data is encoded with;
- `train`: the flow-matching trainer of the joint sequence under the action-centered mask
  (docs/design.md#training-form; the forward is the model's `SVWAM.training_velocity`); `export`: a run's
  checkpoint re-written for distribution;
- `evaluate`: the whole evaluation, from `open_loop` (held-out scenes), `closed_loop` (held-out episodes through
  the `tracker`), `metrics` (the figures) and `runner` (the evaluated planner at the model level);
  `state_baseline`: the learned state-only baseline; `action_attention`: where the action queries look;
- `drive`: the world as a vehicle client of the real service.

Nothing in the serving path imports this package. Units: metres, seconds, radians; world frame x east, y north;
ego poses at the rear axle; planner-frame quantities as in `planner_service.geometry`.
"""

IMAGE_PATHS = ("service", "direct")  # how mosaics are made (`cameras.Mosaics`); here, so the CLI imports no renderer
