//! sfm-deepsfm: the learned refinement stage after DeepSFM (Wei et al., ECCV 2020) — depth and pose cost
//! volumes, the networks in candle, the classical aggregator and the refinement loop. Not implemented yet: this
//! crate is an empty member of the workspace until the DeepSFM issue fills it.
#![deny(missing_docs)]
