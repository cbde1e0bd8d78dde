# torchrl.collectors.distributed.RayCollector: num_workers Ray actors (one CPU each), env.num_envs split among them
# ray_address: a running cluster's head (host:port, ray://host:port or auto); null starts a local
# loopback-only Ray for the run with ray_num_cpus CPUs (null: all of this machine's)
kind: ray
num_workers: 2
ray_address: null
ray_num_cpus: null
