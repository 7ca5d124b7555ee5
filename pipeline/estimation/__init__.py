"""Estimation: the factor graph of the paper -- its factors (:mod:`.factors`), the two-hypothesis online estimator
(:mod:`.estimator`) and the journal that keeps its inputs to roll back and replay (:mod:`.journal`)."""
