# Default library of cost-function primitives for recognition (thesis ch. 4, Fig. 4.2):
# four reaches to four targets in front of the body.  Read by ocr_nodes.core.recognition.primitives.
library:
  # free-form name of this library
  name: four_reaches
  # arm model: 3d (appendix A, q = thz thy thx the) or 2d (appendix B, sagittal plane)
  arm: 3d
  # subject model of the recognizer when the data gives none (sec. 4.3 fixes m = 70 kg)
  subject:
    height_m: 1.75   # body height H, m (segment lengths from Winter's tables)
    mass_kg: 70.0    # body mass, kg
  # mode-switching Markov chain, eq. (4.2): S_ii = 1 - 1/tau
  switching:
    mean_dwell_steps: 10   # tau, mean sampling steps spent in a mode (sec. 4.3: 10)
    # the rate tau's steps are counted at: the thesis's 7 fps tele-immersion stream, so the
    # mean dwell is 10 / 7 = 1.43 s at any frame rate and for irregular or dropped frames
    # (over an interval dt the chain is eq. (4.2)'s matrix to the power dt * 7).
    # 0 = count the frames of the incoming stream (tau = 10 frames at 30 Hz is 0.33 s).
    step_rate_hz: 7.0
  # one entry per mode, in mode-index order (mode 1 of the thesis first)
  #   action: reach = eq. (2.7) (punch = eq. (2.8), planar arm only)
  #   target_m: hand target c relative to the right shoulder, body frame
  #             (x forward, y left, z up), metres
  #   log10_w_p / log10_w_v: weights on terminal position error / terminal joint
  #             velocity (or w_p / w_v); R = I.  3-4 / 2-3 is "ideal reaching" (sec. 2.2.3)
  modes:
    - name: reach_high_right
      action: reach
      target_m: [0.40, -0.20, 0.20]
      log10_w_p: 3.5
      log10_w_v: 2.5
    - name: reach_high_left
      action: reach
      target_m: [0.40, 0.20, 0.20]
      log10_w_p: 3.5
      log10_w_v: 2.5
    - name: reach_low_right
      action: reach
      target_m: [0.45, -0.20, -0.15]
      log10_w_p: 3.5
      log10_w_v: 2.5
    - name: reach_low_left
      action: reach
      target_m: [0.45, 0.20, -0.15]
      log10_w_p: 3.5
      log10_w_v: 2.5
