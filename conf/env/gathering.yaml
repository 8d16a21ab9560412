# The 5x5 gathering game of docs/game.md; every value is a default and can be overridden, e.g. env.gamma=0.95.
_target_: rp_torchrl.game.GameSpec
size: 5
fruit_cells: [4, 20]
start_x: 0
start_y: 24
move_success: 0.8
collision_cost: 5.0
proximity_cost: 2.0
partner_reward: false
gamma: 0.99
tau: 1.0
horizon: 500
