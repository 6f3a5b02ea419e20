"""Tools that run or orchestrate whole convoys: track, demo, launch, report."""
