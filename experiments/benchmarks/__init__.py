"""Benchmarks that print tables (never timed assertions); each is its own program:

python -m experiments.benchmarks.ops      # deformable attention op, fwd and fwd+bwd
python -m experiments.benchmarks.model    # encoder latency, paper configs default/A-D
python -m experiments.benchmarks.loader   # frames/s through decode + transforms
python -m experiments.benchmarks.eval     # nuScenes metric evaluation time
python -m experiments.benchmarks.train    # peak host memory vs clip length
"""
