"""What every stage may use: command-line plumbing, atomic files, progress bars. Imports no
other part of the package."""
