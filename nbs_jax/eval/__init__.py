"""Evaluation: metrics, the benchmark runner behind `nbs eval`, baselines, and
the periodic held-out evaluation of a training run.

    metrics.py    stereo, depth and monocular metrics from per-image sums
    runner.py     `evaluate(source, predict_fn)`: any predictor over any source
    periodic.py   `Evaluator`: held-out evaluation inside the train loop
    baselines.py  OpenCV StereoSGBM and the KITTI devkit's background fill
"""
