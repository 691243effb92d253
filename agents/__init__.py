"""One robot: sensing -> local map -> pose -> delta -> plan and drive to the merger's goal."""
