"""The policy node's parameter table (csil_ros/nodes/parameters.py has the format)."""

TRIGGERS = ('observation', 'timer')
SWAP_POINTS = ('tick', 'episode_end')
# name -> (default, description with unit, (low, high) or None, read-only)
PARAMETERS = {
    'contract': ('reach', "interface contract: a name in config/contracts ('reach') or a path to "
                 'a .yaml file', None, True),
    'robot_id': (0, "robot number: the 'robot' column of its transitions and its episode "
                 'reports', (0, 1_000_000), True),
    'trigger': ('observation', "'observation': act on each new observation, once every "
                'observation topic delivered its message with that header stamp (lockstep); '
                "'timer': act at control_rate_hz on the newest observation (a robot that runs "
                'on its own)', None, True),
    'control_rate_hz': (0.0, "Hz, timer trigger: tick rate; 0 = the contract's control_rate_hz",
                        (0.0, 1000.0), True),
    'swap_at': ('tick', "when received weights replace the active ones: 'tick' (before the "
                "next action) or 'episode_end' (before an episode's first action); an "
                'evaluation episode keeps one version throughout, and with action chunks a '
                'swap waits for the end of the running chunk', None, True),
    'eval_every_steps': (0, 'collected environment steps between evaluation blocks (the first '
                         'block runs at the start: the BC level); collection stops exactly at '
                         'each block; 0 = no evaluation', (0, 2**31 - 1), True),
    'eval_episodes': (10, 'episodes per evaluation block (deterministic: the mode of the '
                      'policy); 0 = no evaluation', (0, 100_000), True),
    'max_env_steps': (0, 'collected environment steps after which collection stops, the final '
                      'evaluation block runs and no more commands are sent; 0 = no limit',
                      (0, 2**31 - 1), True),
    'pace_to_learner': (False, 'send no command (a lockstep bridge then waits too) while the '
                        'collected step count is >= accept_until / pace_robots of '
                        '/csil/learner/status (0 until a status arrives); evaluation episodes '
                        'are never paced; false on a real robot', None, True),
    'pace_robots': (1, 'number of robots sharing the learner, for pace_to_learner',
                    (1, 10_000), True),
    'seed': (0, 'seed of the sampling of collection actions', (0, 2**31 - 1), True),
    'torch_threads': (1, 'torch threads for inference', (1, 256), True),
    'stale_observation_timeout_s': (
        0.5, 's: an observation is stale when it is older than this (timer trigger: the safe '
        'behaviour goes out at every tick until a fresh one arrives), or when the node answered '
        'it and no new one arrived for this long (observation trigger: an ERROR spell, and the '
        'safe behaviour answers the first observation after it); never while the node waits on '
        'purpose (no weights yet, paced, done)', (0.001, 3600.0), True),
    'safe_behaviour': ('hold', 'what the robot gets instead of a command computed from a bad '
                       '(NaN/inf, not fitting the contract) or stale observation: '
                       "'hold' (the last command again; nothing before the first), 'fixed' "
                       "(safe_command) or 'silent' (nothing)", None, True),
    'safe_command': ([0.0], "the command's physical units (push: rad/s): the command of "
                     "safe_behaviour 'fixed', one value per command dimension in the "
                     'contract order, or one value for all; within the contract bounds; '
                     'default 0 = stop, for velocity control', None, True),
    'max_command_change': (0.0, "the command's physical units per command sent: the most a "
                           'value may change from the last command (the limited command is '
                           'sent and its action recorded); 0 = no limit', (0.0, 1e9), True),
    'diagnostics_period_s': (1.0, 's, period of the /diagnostics status', (0.1, 60.0), True),
}
