"""Building the inspection report of the `report` stage: its content (`content`), the HTML page
(`html`, `verdict`, `selection`, `thumbnails`), the figures (`figures`) and the network design
section (`design`)."""
