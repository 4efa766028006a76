"""Benchmarks that print tables (never timed assertions); each is its own program:

python -m experiments.benchmarks.ops      # deformable attention op, fwd and fwd+bwd (+ torch)
python -m experiments.benchmarks.head     # tiny head vs the official PyTorch head, CPU
python -m experiments.benchmarks.memory   # peak host memory: demo training, base forward
python -m experiments.benchmarks.model    # encoder latency, paper configs default/A-D
python -m experiments.benchmarks.loader   # frames/s through decode + transforms
python -m experiments.benchmarks.eval     # nuScenes metric evaluation time
python -m experiments.benchmarks.train    # peak host memory vs clip length

`make bench` runs ops (tiny shapes), head and memory; scripts/gpu_check.py is the GPU set.
"""
