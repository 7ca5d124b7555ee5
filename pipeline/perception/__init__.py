"""Perception: a click to the part's pixels (:mod:`.segment`), its grasp point and visual prior (:mod:`.click`,
:mod:`.prior`), and the articulation-flow network with its training (:mod:`.flow`, :mod:`.flow_train`)."""
