"""Project Autobike's files made first-class: LabVIEW configuration, data logs, trajectories, replay."""
