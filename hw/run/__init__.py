"""Running a plan: checked setpoints, phases, bringing the servos up, the bus cycle, streaming,
following, monitoring, the safe stop, the run log and the operator."""
