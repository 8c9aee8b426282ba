"""switching_policy_node: controller choice from an offline policy table (adapter over metastable.online)."""
