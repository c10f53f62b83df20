"""``cablegrad view``: the robot in 3-D in the browser (viser); see docs/running.md, "Viewing"."""
