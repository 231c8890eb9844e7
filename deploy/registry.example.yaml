# loopwatch registry: the loops ONE daemon watches (here the daemon of area 1).
#
# Installed as /etc/loopwatch/registry.yaml (loopwatch-daemon.service, compose.yaml). The daemon
# watches the file and applies each change without disturbing the other loops; an invalid file
# stops `loopwatch serve` at start with exit code 2 (a hot reload keeps the running loops and
# reports the error). The schema and defaults are in the README ("The registry").
#
# Plant-wide: one daemon per area, each a client of its area router with a registry of its
# area's loops; ids and sample keys carry the area (area1/..., plant/area1/...), so that
# loopwatch/loops/area1/**/alarms is every alarm of area 1.
#
# These three loops are the ones `loopwatch-plant --loops area1/dcmotor1=dc_motor
# --loops area1/fic101=fopdt --loops area1/tic7=sopdt` simulates (as in compose.yaml). The two
# loops given by their orders run the default test for an identified model, the CUSUMs on the
# whitened innovations (test.method cusum, arl0 one false alarm a week); the DC motor, given by
# the paper's coefficients, runs the paper's window test (level 1e-4, alarm.on_delay 100).
loops:
  # the paper's DC motor-generator, with its reduced model (13)
  - id: area1/dcmotor1
    samples: plant/area1/dcmotor1/samples
    model: {a: [-0.8930], b: [0.1067], nk: 1}
    undermodelling: {lags: 20, estimator: diagonal}
    training: {samples: 3000}
    test: {window: 500}
    quality: {liveliness: plant/area1/dcmotor1/samples/alive}

  # a flow loop (first order plus dead time): the model's orders only, identified in training
  - id: area1/fic101
    samples: plant/area1/fic101/samples
    model: {na: 1, nb: 1, nk: 6}
    undermodelling: {lags: 20}
    training: {samples: 3000}
    quality: {liveliness: plant/area1/fic101/samples/alive, stale: 30}

  # a temperature loop (second order plus dead time)
  - id: area1/tic7
    samples: plant/area1/tic7/samples
    model: {na: 1, nb: 1, nk: 4}
    undermodelling: {lags: 20}
    training: {samples: 3000}
    quality: {liveliness: plant/area1/tic7/samples/alive}
