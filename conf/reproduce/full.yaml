# @package _global_
# The full study: the sizes of conf/reproduce.yaml (10^6 fresh paths per policy).
size: full
