# Simulator demo: the privileged expert drives bench2drive-style routes through the simulator pool
# on the embedded local Ray cluster. Override any key from the command line: key=value.
episodes: 10
output_dir: runs/sim_demo
record_route_id: 0
cluster:
  num_cpus: 2
pool:
  num_actors: 2
  envs_per_actor: 2
env:
  suite: bench2drive
