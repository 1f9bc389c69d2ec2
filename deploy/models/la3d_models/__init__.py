"""la3d's model servers: the real model packages behind la3d's tensor table, over the Open
Inference Protocol (KServe's `ModelServer`), several models in one process."""
