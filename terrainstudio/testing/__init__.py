"""Test data generators, for the test suite and the benchmarks only: nothing in the product imports
this package.

They live in the package (not under ``tests/``) because ``benchmarks/`` needs them too and runs
without the test tree on its path. Each writes a small deterministic recording with known truth
through the real writers:

* :mod:`terrainstudio.testing.synthetic`: ``make_synthetic_session``, a session on an analytic
  terrain (figure-eight drive, lidar, tilting RGB-D camera, truth layers);
* :mod:`terrainstudio.testing.synthetic_bag`: ``write_synthetic_bag``, ROS1 / ROS2 / MCAP
  recordings for the importers, with the truth they should recover;
* :mod:`terrainstudio.testing.rerun_testdata`: ``write_rerun_test_session``, a session with
  everything a rerun recording can show, quick to write at 10,000 frames.
* :mod:`terrainstudio.testing.striped`: ``make_striped_session``, a quadruped trotting over flat
  terrain stripes with exact per-pixel truth classes (the label tests);
* :mod:`terrainstudio.testing.wall`: ``make_wall_session``, a climbing wall seen by an RGB-D camera
  with true hold masks (the hold tests);
* :mod:`terrainstudio.testing.physics_reference`: ``slsqp_rest``, an independent reference for the
  pose solver (scipy SLSQP on doc 000 eq. 5 with bilinear heights; the polish test, bench_physics).

``tests/conftest.py`` builds the shared sessions once per test run from these.
"""
