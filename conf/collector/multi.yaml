# torchrl.collectors.MultiSyncCollector: num_workers processes, env.num_envs split among them
kind: multi
num_workers: 2
