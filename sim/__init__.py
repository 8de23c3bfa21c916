"""The LiDAR simulator (procedural city, snow, exact poses and labels) and the small analytic scene
that export, parity and the tests use as example inputs. May import ``snowlo.runtime``; the vehicle
runtime never imports this package."""
