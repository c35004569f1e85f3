"""What the commands run: generate, evaluate, the experiments, the benchmarks, check and video.
Jobs call the library; the library never imports a job."""
