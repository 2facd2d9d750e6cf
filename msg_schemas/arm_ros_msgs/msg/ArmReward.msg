# ARM's reward signal for one 1 Hz tick (one message per tick).

# Tri-state advantage values (paper Sec. 3.2.2).
int8 ADVANTAGE_REGRESS=-1
int8 ADVANTAGE_STAGNANT=0
int8 ADVANTAGE_PROGRESS=1

# stamp: the stamp of the newest input frame in the window (not the publish time), so the
# signal lines up with the observation it judges; frame_id: unused (empty).
std_msgs/Header header

# Tri-state advantage of the interval that ends at this tick (argmax of advantage_probs):
# -1 regressive, 0 stagnant, +1 progressive.
int8 advantage

# Interval head softmax, ordered [p(regress), p(stagnant), p(progress)]; sums to 1.
float32[3] advantage_probs

# Completion head probability that the task is complete at this tick, in [0, 1].
float32 completion

# Running task progress in [0, 1], reconstructed from the interval predictions and anchored by
# completion (paper Sec. 3.3).
float32 progress

# Stamps of the window's frames, oldest first; the last one equals header.stamp.
builtin_interfaces/Time[] window_stamps

# Identifier of the checkpoint that produced this message (name plus content hash).
string model_id
