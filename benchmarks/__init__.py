"""Speed, accuracy and memory benchmarks of chained-env against Gymnasium's CartPole: ``python -m benchmarks.run``."""
