"""The chain rule across stages: the pipeline ``p -> X -> I -> l`` and its VJPs, the fused
single-framework path, gradient checks and simulator comparisons."""
