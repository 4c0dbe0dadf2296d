# The default shield rule, tau chosen by the protocol: critic-only switching on Q(s, a_nom) < tau, the critic's
# safest action as the fallback.
tau: auto
mode: critic
fallback: safest
rescale_gaps: false
world_model: null
nominal_keys: null
critic_keys: null
