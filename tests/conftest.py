import os

# keep torch/numpy from oversubscribing the 2 CI cores
os.environ.setdefault("OMP_NUM_THREADS", "1")
