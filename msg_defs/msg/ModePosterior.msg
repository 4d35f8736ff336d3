# Posterior over the cost-function primitives (modes) of one body after one observation
# (thesis eq. 4.11), published by the recognizer.
std_msgs/Header header
string body_id

# Mode names (from the primitive library) and their posterior probabilities; same length,
# probabilities sum to 1.
string[] modes
float64[] probabilities

# Index into `modes` of the maximum a-posteriori mode, and its name.
uint32 map_index
string map_mode

# Effective sample size of the particle weights after this step (1 .. particles).
float64 effective_sample_size
uint32 particles

# log p(y_k | y_1:k-1): the filter's predictive log-likelihood of this observation.
# NaN on prediction-only steps (prediction_only = true): there is no observation to score
# (missing, gated out as an outlier, or a repeated stamp). Test with isnan(), never compare.
float64 log_likelihood

# Wall-clock time of this filter step in milliseconds.
float64 step_time_ms

# Share of receding-horizon solves in this step that fell back to an exact solve (0..1).
float64 exact_fallback_share

# True when this observation was missing/rejected and the step was prediction-only; the
# header stamp is then that frame's, never older than the body's last accepted frame.
bool prediction_only

# True when the filter was re-initialised from this observation: all weights vanished, the
# body's stream restarted (its clock jumped, e.g. a looped bag), or the filter settings
# changed at run time.
bool reinitialised
