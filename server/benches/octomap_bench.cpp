// Reference timings from Debian's OctoMap (liboctomap-dev), driven by the
// Rust bench `server/benches/map.rs` through `server/benches/octomap.rs`.
//
// Build: g++ -O2 -std=c++17 octomap_bench.cpp -o octomap_bench -loctomap -loctomath
//
// Usage:
//   octomap_bench insert <scans.graph> <resolution> <passes> <reps>
//   octomap_bench query  <map.ot> <boxes.txt> <reps>
//
// Output: one result per line, whitespace-separated `key value` pairs.
//   insert rep R pass P seconds S          (R, P start at 1)
//   memory_bytes N / nodes N / leaves N    (tree after pass 1 of rep 1)
//   query box I answer A ns_median X       (I starts at 0; A: 0 free, 1 unknown, 2 occupied)
//   leafquery box I answer A ns_median X
//   checksum N                             (sum of all answers, keeps work observable)
// Errors go to stderr with a non-zero exit status.

#include <octomap/octomap.h>
#include <octomap/OcTree.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <iostream>
#include <limits>
#include <memory>
#include <sstream>
#include <string>
#include <vector>

namespace {

using Clock = std::chrono::steady_clock;

volatile uint64_t g_sink = 0;

int usage() {
  std::cerr << "usage:\n"
               "  octomap_bench insert <scans.graph> <resolution> <passes> <reps>\n"
               "  octomap_bench query <map.ot> <boxes.txt> <reps>\n";
  return 2;
}

bool parse_double(const char* s, double& out) {
  char* end = nullptr;
  out = std::strtod(s, &end);
  return end != s && *end == '\0' && std::isfinite(out);
}

bool parse_count(const char* s, unsigned long& out) {
  char* end = nullptr;
  if (*s == '-') return false;
  out = std::strtoul(s, &end, 10);
  return end != s && *end == '\0' && out > 0;
}

bool file_readable(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return f.good();
}

// ---------------------------------------------------------------- insert

int run_insert(const std::string& graph_path, double resolution, unsigned long passes,
               unsigned long reps) {
  if (!file_readable(graph_path)) {
    std::cerr << "octomap_bench: cannot open graph file " << graph_path << "\n";
    return 1;
  }
  octomap::ScanGraph graph;
  if (!graph.readBinary(graph_path) || graph.size() == 0) {
    std::cerr << "octomap_bench: cannot read scan graph (or it is empty): " << graph_path
              << "\n";
    return 1;
  }

  uint64_t memory_bytes = 0, nodes = 0, leaves = 0;
  for (unsigned long rep = 1; rep <= reps; ++rep) {
    octomap::OcTree tree(resolution);
    for (unsigned long pass = 1; pass <= passes; ++pass) {
      const auto t0 = Clock::now();
      for (octomap::ScanGraph::iterator it = graph.begin(); it != graph.end(); ++it) {
        // Same call as graph2tree: ScanNode overload (applies the node pose),
        // maxrange -1, no lazy evaluation, no discretization.
        tree.insertPointCloud(**it, -1.0, false, false);
      }
      const auto t1 = Clock::now();
      const double secs = std::chrono::duration<double>(t1 - t0).count();
      std::printf("insert rep %lu pass %lu seconds %.9f\n", rep, pass, secs);
      std::fflush(stdout);
      if (rep == 1 && pass == 1) {
        memory_bytes = tree.memoryUsage();
        nodes = tree.size();
        leaves = tree.getNumLeafNodes();
      }
    }
    g_sink = g_sink + tree.size();
  }
  std::printf("memory_bytes %llu\n", static_cast<unsigned long long>(memory_bytes));
  std::printf("nodes %llu\n", static_cast<unsigned long long>(nodes));
  std::printf("leaves %llu\n", static_cast<unsigned long long>(leaves));
  std::printf("checksum %llu\n", static_cast<unsigned long long>(g_sink));
  return 0;
}

// ---------------------------------------------------------------- query

struct Box {
  double min[3];
  double max[3];
};

// Inclusive finest-level key range of the voxels whose cube overlaps the box
// interior, plus whether the range had to be clamped to the tree's key space.
struct KeyRange {
  int lo[3];
  int hi[3];
  bool clamped;
  uint64_t voxels;  // voxel count of the unclamped range (0 if empty)
};

enum Answer : unsigned { kFree = 0, kUnknown = 1, kOccupied = 2 };

// Same arithmetic as OcTreeBaseImpl::coordToKey: floor(coord * (1/res)) + tree_max_val.
KeyRange key_range(const octomap::OcTree& tree, const Box& b) {
  const double factor = 1.0 / tree.getResolution();
  const long long max_val = 1LL << (tree.getTreeDepth() - 1);  // tree_max_val
  const long long key_limit = 2 * max_val - 1;                 // largest valid key
  KeyRange r{};
  r.clamped = false;
  r.voxels = 1;
  for (int a = 0; a < 3; ++a) {
    long long lo = static_cast<long long>(std::floor(factor * b.min[a])) + max_val;
    long long hi = static_cast<long long>(std::ceil(factor * b.max[a])) - 1 + max_val;
    if (hi < lo) {
      r.voxels = 0;
    } else if (r.voxels != 0) {
      r.voxels *= static_cast<uint64_t>(hi - lo + 1);
    }
    if (lo < 0) { lo = 0; r.clamped = true; }
    if (hi > key_limit) { hi = key_limit; r.clamped = true; }
    r.lo[a] = static_cast<int>(std::min(lo, key_limit + 1));
    r.hi[a] = static_cast<int>(std::max(hi, -1LL));
  }
  if (r.voxels == 0) r.clamped = false;  // empty box: nothing to look at
  return r;
}

// OctoMap's way: search() every finest voxel, stop at the first occupied one.
unsigned query_search(const octomap::OcTree& tree, const KeyRange& r) {
  if (r.voxels == 0) return kFree;
  bool unknown = r.clamped;
  for (int x = r.lo[0]; x <= r.hi[0]; ++x) {
    for (int y = r.lo[1]; y <= r.hi[1]; ++y) {
      for (int z = r.lo[2]; z <= r.hi[2]; ++z) {
        const octomap::OcTreeKey key(static_cast<octomap::key_type>(x),
                                     static_cast<octomap::key_type>(y),
                                     static_cast<octomap::key_type>(z));
        const octomap::OcTreeNode* n = tree.search(key);
        if (n == nullptr) {
          unknown = true;
        } else if (tree.isNodeOccupied(n)) {
          return kOccupied;
        }
      }
    }
  }
  return unknown ? kUnknown : kFree;
}

// Leaf iteration: walk the leaves overlapping the key range, accumulate the
// number of finest voxels they cover inside it; fewer than the box has means
// part of the box is unknown.
unsigned query_leafs(const octomap::OcTree& tree, const KeyRange& r) {
  if (r.voxels == 0) return kFree;
  if (r.lo[0] > r.hi[0] || r.lo[1] > r.hi[1] || r.lo[2] > r.hi[2]) return kUnknown;
  const octomap::OcTreeKey kmin(static_cast<octomap::key_type>(r.lo[0]),
                                static_cast<octomap::key_type>(r.lo[1]),
                                static_cast<octomap::key_type>(r.lo[2]));
  const octomap::OcTreeKey kmax(static_cast<octomap::key_type>(r.hi[0]),
                                static_cast<octomap::key_type>(r.hi[1]),
                                static_cast<octomap::key_type>(r.hi[2]));
  const unsigned depth = tree.getTreeDepth();
  uint64_t covered = 0;
  for (auto it = tree.begin_leafs_bbx(kmin, kmax), end = tree.end_leafs_bbx(); it != end;
       ++it) {
    const unsigned level = depth - it.getDepth();
    const octomap::OcTreeKey base = it.getIndexKey();  // lowest key the leaf covers
    const int span = 1 << level;
    uint64_t inside = 1;
    for (int a = 0; a < 3; ++a) {
      const int lo = std::max<int>(base[a], r.lo[a]);
      const int hi = std::min<int>(base[a] + span - 1, r.hi[a]);
      if (hi < lo) { inside = 0; break; }
      inside *= static_cast<uint64_t>(hi - lo + 1);
    }
    // OctoMap's bbx test is inclusive on the upper face of coarse nodes, so
    // a leaf that only touches the range can be reported; skip it.
    if (inside == 0) continue;
    if (tree.isNodeOccupied(*it)) return kOccupied;
    covered += inside;
  }
  return covered < r.voxels ? kUnknown : kFree;
}

bool read_boxes(const std::string& path, std::vector<Box>& boxes) {
  std::ifstream in(path);
  if (!in) {
    std::cerr << "octomap_bench: cannot open boxes file " << path << "\n";
    return false;
  }
  std::string line;
  unsigned long lineno = 0;
  while (std::getline(in, line)) {
    ++lineno;
    const auto first = line.find_first_not_of(" \t\r");
    if (first == std::string::npos || line[first] == '#') continue;
    std::istringstream ss(line);
    Box b{};
    if (!(ss >> b.min[0] >> b.min[1] >> b.min[2] >> b.max[0] >> b.max[1] >> b.max[2])) {
      std::cerr << "octomap_bench: " << path << ":" << lineno
                << ": expected `minx miny minz maxx maxy maxz`\n";
      return false;
    }
    std::string extra;
    if (ss >> extra) {
      std::cerr << "octomap_bench: " << path << ":" << lineno << ": trailing text\n";
      return false;
    }
    for (int a = 0; a < 3; ++a) {
      if (!std::isfinite(b.min[a]) || !std::isfinite(b.max[a])) {
        std::cerr << "octomap_bench: " << path << ":" << lineno << ": non-finite value\n";
        return false;
      }
    }
    boxes.push_back(b);
  }
  return true;
}

double median(std::vector<double>& v) {
  std::sort(v.begin(), v.end());
  const size_t n = v.size();
  return (n % 2 == 1) ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

template <typename F>
void time_boxes(const char* label, const octomap::OcTree& tree, const std::vector<Box>& boxes,
                unsigned long reps, F query) {
  std::vector<std::vector<double>> ns(boxes.size(), std::vector<double>(reps));
  std::vector<unsigned> answers(boxes.size(), 0);
  for (unsigned long rep = 0; rep < reps; ++rep) {
    for (size_t i = 0; i < boxes.size(); ++i) {
      const auto t0 = Clock::now();
      // The key conversion is part of the query.
      const KeyRange r = key_range(tree, boxes[i]);
      const unsigned a = query(tree, r);
      const auto t1 = Clock::now();
      ns[i][rep] = std::chrono::duration<double, std::nano>(t1 - t0).count();
      answers[i] = a;  // the tree is read-only, so every rep gives the same answer
      g_sink = g_sink + a + r.voxels;
    }
  }
  for (size_t i = 0; i < boxes.size(); ++i) {
    std::printf("%s box %zu answer %u ns_median %.1f\n", label, i, answers[i], median(ns[i]));
  }
  std::fflush(stdout);
}

int run_query(const std::string& map_path, const std::string& boxes_path, unsigned long reps) {
  if (!file_readable(map_path)) {
    std::cerr << "octomap_bench: cannot open map file " << map_path << "\n";
    return 1;
  }
  std::unique_ptr<octomap::AbstractOcTree> abstract(octomap::AbstractOcTree::read(map_path));
  if (!abstract) {
    std::cerr << "octomap_bench: cannot read .ot file " << map_path << "\n";
    return 1;
  }
  const octomap::OcTree* tree = dynamic_cast<const octomap::OcTree*>(abstract.get());
  if (tree == nullptr) {
    std::cerr << "octomap_bench: " << map_path << " holds a " << abstract->getTreeType()
              << ", not an OcTree\n";
    return 1;
  }
  std::vector<Box> boxes;
  if (!read_boxes(boxes_path, boxes)) return 1;

  time_boxes("query", *tree, boxes, reps, query_search);
  time_boxes("leafquery", *tree, boxes, reps, query_leafs);
  std::printf("checksum %llu\n", static_cast<unsigned long long>(g_sink));
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 2) return usage();
  const std::string mode = argv[1];
  if (mode == "insert") {
    if (argc != 6) return usage();
    double res = 0.0;
    unsigned long passes = 0, reps = 0;
    if (!parse_double(argv[3], res) || res <= 0.0) {
      std::cerr << "octomap_bench: bad resolution '" << argv[3] << "'\n";
      return 2;
    }
    if (!parse_count(argv[4], passes) || !parse_count(argv[5], reps)) {
      std::cerr << "octomap_bench: passes and reps must be positive integers\n";
      return 2;
    }
    return run_insert(argv[2], res, passes, reps);
  }
  if (mode == "query") {
    if (argc != 5) return usage();
    unsigned long reps = 0;
    if (!parse_count(argv[4], reps)) {
      std::cerr << "octomap_bench: reps must be a positive integer\n";
      return 2;
    }
    return run_query(argv[2], argv[3], reps);
  }
  std::cerr << "octomap_bench: unknown mode '" << mode << "'\n";
  return usage();
}
