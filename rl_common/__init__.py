"""Generic file I/O that every package of the project imports: atomic writes and recovery (``rl_common.io``),
torch state dicts as safetensors plus JSON (``rl_common.state``) and SB3 loggers (``rl_common.logs``). It imports
no other package of the project, so any of them may depend on it."""
