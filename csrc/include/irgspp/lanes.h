// Warp-level helper of the persistent-lanes loops (bvh_lanes.h, the mesh queries), written once
// for host and device.
#pragma once

#include "irgspp/common.h"

namespace irgspp {

// Whether the lanes for which `ready` holds go ahead now: on the GPU once at least half of the warp's
// lanes still in the loop are ready (a ballot over __activemask()), so that a long branch runs for
// many lanes at once instead of for the one or two that reach it in a given iteration; on the CPU
// at once. It only moves WHEN such a lane does its work, never what it computes.
IRGS_HD bool lanes_batch_ready(bool ready) {
#if defined(__CUDA_ARCH__)
  const unsigned live = __activemask();
  const unsigned r = __ballot_sync(live, ready);
  return 2 * __popc(r) >= __popc(live);
#else
  return ready;
#endif
}

}  // namespace irgspp
