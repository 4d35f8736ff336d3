"""
Simulated people and trackers, and the switch oracle.

:mod:`ocr_nodes.core.sim.tracker` is the synthetic body tracker (body points of an arm
motion, world frame, noise; also the tracks of the ch. 3 checks),
:mod:`ocr_nodes.core.sim.cubic_motion` the forward-optimal motions of the ch. 3 data,
:mod:`ocr_nodes.core.sim.demo_data` the person switching between the primitives of the
ch. 4 demo bags and :mod:`ocr_nodes.core.sim.switch_oracle` the switch information of such
a motion.
"""
