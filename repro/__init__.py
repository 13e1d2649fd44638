"""The reproduction machinery: the experiments, their report and figures, the benchmark and the pipeline diagram."""
