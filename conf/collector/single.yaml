# torchrl.collectors.Collector in the training process
kind: single
