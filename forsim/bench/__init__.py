"""The benchmarks, ``python -m forsim.bench {env,planner,forward,world,parity,evallog,fidelity,predictor,threads}
[options]`` (:mod:`forsim.bench.__main__`).

One module per benchmark (``env``, ``planner``, ``forward``, ``world``, ``parity``, ``evallog``, ``fidelity``,
``predictor``, ``threads``), each with
``HELP``, ``add_arguments(parser)`` and ``run(args)``; ``common`` holds what they share. The modules import only
``common`` and library code, never each other.
"""
