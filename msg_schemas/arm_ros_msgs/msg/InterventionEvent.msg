# A DAgger intervention monitor event.

# Values of kind.
uint8 KIND_REQUEST=0         # the policy looks like it is failing: a human should take over
uint8 KIND_CLEAR=1           # the evidence for a pending request went away before a takeover
uint8 KIND_TAKEOVER_START=2  # a human took over (teleop flag raised or leader arms moved)
uint8 KIND_TAKEOVER_END=3    # the human handed control back

# stamp: the stamp of the ArmReward tick (or takeover signal) that caused the event.
std_msgs/Header header

# One of the KIND_* values above.
uint8 kind

# Why: the rule that fired for a request ("regress_k_of_n", "progress_drop", "stagnant"),
# the signal for a takeover ("teleop_flag", "leader_motion"); empty otherwise.
string reason

# Running task progress in [0, 1] at the event.
float32 progress

# Tri-state advantage (-1, 0, +1) of the tick at the event.
int8 advantage
