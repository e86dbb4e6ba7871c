"""The control process's link to the server: commands, status reports and uploads, and what
it does while the server is away."""
