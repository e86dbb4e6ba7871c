"""Who holds the leader and presses the buttons: the input bus (handle, keyboard, console,
3D view), the simulated operator and the mouse operator of the 3D view."""
