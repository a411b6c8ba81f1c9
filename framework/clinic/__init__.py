"""The clinic's side of the project: the trial database (subjects, sessions,
trials), trial comparison and export, and blinded controller studies.

Nothing here runs in the control process: the recorder, the CLI and the
dashboard use it from their own processes.
"""
