# @package _global_
# The paper's two-link experiment (section IV). The defaults already are the paper's setting;
# this file only names it.
experiment_name: two_link
